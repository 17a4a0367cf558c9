"""`scope-jax` command line: one subcommand per job. Heavy imports happen inside each
subcommand so `scope-jax --help` answers at once."""

from __future__ import annotations

import argparse
import sys

from scope_jax import interrupts
from scope_jax.errors import ConfigError
from scope_jax.presets import PRESETS

DEFAULT_TASKS = "../shared/data/adapt_textcraft_test200.jsonl"


def _task_file_problem(path: str, flag: str = "--tasks") -> str | None:
    """Why `path` cannot be read as a task file (checked before any work), or None."""
    import os

    if os.path.isdir(path):
        return f"{flag} {path} is a folder; give a JSONL task file"
    if not os.path.exists(path):
        return f"task file not found: {path}"
    if not os.access(path, os.R_OK):
        return f"{flag} {path} cannot be read (permission denied)"
    return None


def _out_folder_problem(path: str, flag: str = "--out", files: tuple[str, ...] = ()) -> str | None:
    """Why results cannot be written into folder `path` (or the `files` in it), or None."""
    import os

    if os.path.exists(path) and not os.path.isdir(path):
        return f"{flag} {path} is a file, not a folder; give a folder for the results"
    parent = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        return f"{flag} {path}: {parent} is a file, so the folder cannot be made"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{flag} {path}: {parent} is not writable"
    for name in files:
        if os.path.isdir(os.path.join(path, name)):
            return f"{flag} {path}: {os.path.join(path, name)} is a folder; it would be a file"
    return None


def _error(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def _play(args) -> int:
    from scope_jax.env.tasks import load_task_file
    from scope_jax.text.textenv import TextCraftEnv

    if args.tasks and (problem := _task_file_problem(args.tasks)):
        return _error(problem)
    env = TextCraftEnv(strict_commands=args.strict)
    if args.tasks:
        loaded = load_task_file(args.tasks, env.book, env.world.max_commands)
        for error in loaded.errors:
            print(f"warning: {error}", file=sys.stderr)
        match = [r for r in loaded.records if r.line == args.line]
        if not loaded.records and not loaded.errors:
            return _error(f"no task could be loaded from {args.tasks}: it holds no task lines")
        if not match:
            lines = ", ".join(str(r.line) for r in loaded.records[:10]) or "none"
            print(
                f"error: no loadable task on line {args.line} of {args.tasks} "
                f"(loadable lines start: {lines})",
                file=sys.stderr,
            )
            return 2
        obs, _ = env.reset(options={"goal": match[0].goal, "commands": match[0].commands})
    else:
        obs, _ = env.reset(seed=args.seed)
    print(obs)
    print(
        "\nType actions (`get 1 oak logs`, `craft 4 oak planks using 1 oak logs`, "
        "`inventory`); `help` repeats the task, `quit` or Ctrl-D ends."
    )
    steps = 0
    while True:
        try:
            line = input("> ")
        except EOFError:
            print()
            break
        except KeyboardInterrupt:  # Ctrl-C at the prompt ends the game, as Ctrl-D does
            print()
            return interrupts.EXIT_STATUS
        action = line.strip("\n")
        if action.strip() in ("quit", "exit"):
            break
        if action.strip() == "help":
            print(obs)
            continue
        observation, reward, terminated, _, _ = env.step(action)
        steps += 1
        print(observation)
        if terminated:
            print(f"Goal crafted in {steps} steps. Reward {reward}.")
            if not args.keep_going:
                return 0
    return 0


def _plan(args) -> int:
    from scope_jax.evaluation.planner_eval import evaluate_planner, format_table, write_result

    problem = _task_file_problem(args.tasks) or _out_folder_problem(args.out)
    if problem:
        return _error(problem)
    result = evaluate_planner(args.tasks, max_steps=args.max_steps)
    for error in result["summary"]["load_errors"]:
        print(f"warning: {error}", file=sys.stderr)
    print(format_table(result))
    path = write_result(result, args.out)
    print(f"\nper-game results: {path}")
    return 0


def _data(args) -> int:
    import os
    import time

    from tqdm import tqdm

    from scope_jax.data.build import build_dataset, format_summary
    from scope_jax.data.storage import overwrite_problem, save_dataset
    from scope_jax.data.types import check_decompositions
    from scope_jax.presets import get_preset

    try:
        names = check_decompositions([n.strip() for n in args.decompositions.split(",")])
    except ValueError as error:
        print(f"error: --decompositions: {error}", file=sys.stderr)
        return 2
    if os.path.exists(args.out) and not args.overwrite:
        print(f"error: --out {args.out} exists (pass --overwrite to replace it)", file=sys.stderr)
        return 2
    # Before the minutes of generation, not after: a path under a file, a file, or a folder
    # that is not a dataset (which --overwrite would delete).
    problem = _out_folder_problem(args.out)
    if problem is None and (refused := overwrite_problem(args.out)):
        problem = f"--out: {refused}"
    if problem:
        return _error(problem)
    preset = get_preset(args.preset).data
    n_train = preset.n_train if args.n is None else args.n
    n_valid = preset.n_valid if args.n_valid is None else args.n_valid
    n_test = preset.n_test if args.n_test is None else args.n_test
    started = time.perf_counter()
    with tqdm(total=n_train + n_valid + n_test, unit="traj", desc="generating") as bar:
        dataset = build_dataset(
            preset.demos, args.seed, n_train, n_valid, n_test, names, preset=args.preset,
            progress=lambda kept, total: bar.update(kept - bar.n),
        )  # fmt: skip
    saving = time.perf_counter()
    dataset.manifest["stats"]["save_s"] = 0.0
    path = save_dataset(dataset, args.out, overwrite=args.overwrite)
    dataset.manifest["stats"]["save_s"] = time.perf_counter() - saving
    dataset.manifest["stats"]["build_s"] = time.perf_counter() - started
    print(format_summary(dataset.manifest))
    print(f"dataset: {path}")
    return 0


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _at_least_one(text: str) -> int:
    value = _integer(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return value


def _params(args) -> int:
    import json

    from scope_jax.models.params import count_params, format_param_counts
    from scope_jax.presets import get_preset
    from scope_jax.text.tokenizer import default_tokenizer

    vocab_size = args.vocab_size or default_tokenizer().vocab_size
    # The run preset's models (the quick preset runs the cpu widths), not a width table of
    # the same name.
    counts = count_params(get_preset(args.preset).models, vocab_size)
    print(json.dumps(counts, indent=1) if args.json else format_param_counts(counts))
    return 0


def _presets(args) -> int:
    from scope_jax.presets import describe

    for name in [args.name] if args.name else list(PRESETS):
        print(describe(PRESETS[name]))
    return 0


def _run(args) -> int:
    from scope_jax.pipeline.run import run_pipeline
    from scope_jax.training.checkpoint import CheckpointMismatchError

    out = args.out or f"runs/{args.preset}-{args.subgoals}-seed{args.seed}"
    if problem := _out_folder_problem(out):
        return _error(problem)
    if args.coordinator is not None and (args.num_processes is None or args.process_id is None):
        print("error: --coordinator needs --num-processes and --process-id", file=sys.stderr)
        return 2
    try:
        with interrupts.handling():
            if args.coordinator is not None:
                from scope_jax.parallel import initialize_distributed

                initialize_distributed(args.coordinator, args.num_processes, args.process_id)
            result = run_pipeline(args.preset, out, args.seed, args.subgoals, resume=args.resume,
                                  progress=not args.quiet, devices=args.devices)  # fmt: skip
    except (CheckpointMismatchError, ConfigError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        _settle()
        interrupts.clear()
        print(f"\ninterrupted ({str(stop) or 'SIGINT'}): rerun with --resume --out {out} "
              "to continue", file=sys.stderr)  # fmt: skip
        return interrupts.EXIT_STATUS
    print()
    print(result["table"])
    print(f"\nresults: {out}/results.json, {out}/results.md, {out}/timings.json")
    return 0


def _settle() -> None:
    """Wait for the computations JAX still has in flight: an interpreter that exits while
    XLA threads run can crash in native code instead of exiting with the resume hint."""
    try:
        import jax

        for array in jax.live_arrays():
            array.block_until_ready()
    except Exception:  # noqa: BLE001 -- best effort on the way out; the exit status stands
        pass


def _load_run(folder: str):
    from scope_jax.pipeline.trained import load_run

    try:
        return load_run(folder)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return None


def _eval(args) -> int:
    import json
    import os

    from scope_jax.pipeline.run import strip_timings
    from scope_jax.pipeline.trained import evaluate_file

    out = args.out or os.path.join(args.checkpoint, "eval")
    stem = os.path.splitext(os.path.basename(args.tasks))[0]
    written = (f"{stem}_games.jsonl", f"{stem}_summary.json")
    problem = _task_file_problem(args.tasks) or _out_folder_problem(out, files=written)
    if problem:  # before the run is loaded and evaluated, so no work is thrown away
        return _error(problem)
    run = _load_run(args.checkpoint)
    if run is None:
        return 2
    try:
        summary, rows, errors, _, _ = evaluate_file(run, args.tasks)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for error in errors:
        print(f"warning: {error}", file=sys.stderr)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, f"{stem}_games.jsonl"), "w") as fp:
        fp.writelines(json.dumps(r) + "\n" for r in rows)
    with open(os.path.join(out, f"{stem}_summary.json"), "w") as fp:
        json.dump({"tasks": args.tasks, "load_errors": errors, **summary}, fp, indent=2)
    shown = strip_timings(summary)
    width = max(len(k) for k in shown)
    print(f"{len(rows)} games from {args.tasks} ({len(errors)} lines not loaded)")
    for k, v in shown.items():
        print(f"  {k:<{width}}  {v:.4f}" if isinstance(v, float) else f"  {k:<{width}}  {v}")
    print(f"  {'seconds_batched':<{width}}  {summary['seconds_batched']:.3f} (after compilation)")
    print(f"\nper-game results: {out}/{stem}_games.jsonl")
    return 0


def _trace(args) -> int:
    import jax

    from scope_jax import keys
    from scope_jax.evaluation.games import agent_evaluate, format_trace
    from scope_jax.pipeline.budget import acting
    from scope_jax.pipeline.evaluation import test_games
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.pipeline.trained import evaluate_file
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    if args.tasks and (problem := _task_file_problem(args.tasks)):
        return _error(problem)
    run = _load_run(args.checkpoint)
    if run is None:
        return 2
    tokenizer, world, book = default_tokenizer(), default_world(), default_book()
    if args.tasks:
        try:
            summary, rows, errors, trace, task = evaluate_file(run, args.tasks)
        except (ConfigError, FileNotFoundError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        n = len(rows)
    else:
        task = test_games(run.dataset, world, run.identity["seed"],
                          run.budget.evaluation.test_games)  # fmt: skip
        n = int(task.goal.shape[0])
        if not 0 <= args.game < n:
            print(f"error: --game must be in 0..{n - 1} (the test split's games)", file=sys.stderr)
            return 2
        task = jax.tree.map(lambda x: x[args.game : args.game + 1], task)
        models = rollout_models(run.config, rollout_width(run.config, task.commands))
        key = keys.key_for(0, "evaluation", keys.MEASURE)
        evaluate = agent_evaluate(
            models, world, tokenizer.tables, run.budget.subgoal_budget,
            run.budget.rollout_steps, run.budget.decomposition, **acting(run.budget),
        )  # fmt: skip
        trace = evaluate(run.agent, key, task)
        print(format_trace(trace, task, 0, tokenizer, book))
        return 0
    for error in errors:
        print(f"warning: {error}", file=sys.stderr)
    if not 0 <= args.game < n:
        print(f"error: --game must be in 0..{n - 1} (the games of {args.tasks})", file=sys.stderr)
        return 2
    if errors and "line" in rows[args.game]:  # dropped lines shift the game numbers
        print(f"game {args.game}: line {rows[args.game]['line']} of {args.tasks}")
    print(format_trace(trace, task, args.game, tokenizer, book))
    return 0


def _non_negative_int(text: str) -> int:
    value = _integer(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scope-jax",
        description="SCOPE hierarchical planning on TextCraft, as pure JAX functions.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    play = sub.add_parser("play", help="play TextCraft in the terminal")
    play.add_argument(
        "--seed",
        type=_non_negative_int,
        default=0,
        help="goal by seed, as the reference's reset(seed) (default 0)",
    )
    play.add_argument("--tasks", help="a JSONL task file (goal, commands) instead of a seed")
    play.add_argument("--line", type=int, default=1, help="line of --tasks to play (1-based)")
    play.add_argument(
        "--strict", action="store_true", help="crafts must use a recipe among the task's commands"
    )
    play.add_argument(
        "--keep-going", action="store_true", help="keep playing after the goal is crafted"
    )
    play.set_defaults(func=_play)

    plan = sub.add_parser(
        "plan", help="the expert planner on a task file, in the JAX env (success ceiling)"
    )
    plan.add_argument(
        "--tasks", default=DEFAULT_TASKS, help=f"JSONL task file (default {DEFAULT_TASKS})"
    )
    plan.add_argument(
        "--max-steps", type=_at_least_one, default=64, help="step cap per game (default 64)"
    )
    plan.add_argument(
        "--out",
        default="runs/planner",
        help="folder for planner_results.json/.md (default runs/planner)",
    )
    plan.set_defaults(func=_plan)

    data = sub.add_parser(
        "data", help="generate suboptimal demonstrations with subgoals into a dataset folder"
    )
    data.add_argument(
        "--preset",
        choices=list(PRESETS),
        default="quick",
        help="the data sizes of a preset (`scope-jax presets`): smoke 64, quick 8K, cpu 20K, "
        "paper 500K train trajectories, each +1K valid +1K test (smoke: +16 +16) "
        "(default quick)",
    )
    data.add_argument("--out", required=True, help="dataset folder to write")
    data.add_argument("--seed", type=_non_negative_int, default=0, help="PRNG seed (default 0)")
    data.add_argument("--n", type=_at_least_one, help="train trajectories (default: preset's)")
    data.add_argument(
        "--n-valid", type=_non_negative_int, help="valid trajectories (default: preset's)"
    )
    data.add_argument(
        "--n-test", type=_non_negative_int, help="test trajectories (default: preset's)"
    )
    data.add_argument(
        "--decompositions",
        default="llm,hand,noqty,flat,remap-0.25,remap-0.5,remap-1.0",
        help="comma-separated subgoal decompositions to compute (default: all)",
    )
    data.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    data.set_defaults(func=_data)

    run = sub.add_parser(
        "run",
        help="the whole pipeline: data, autoencoder, EWM, employee and manager imitation "
        "and CEM, evaluation; prints the results table",
    )
    run.add_argument("--preset", choices=list(PRESETS), default="quick",
                     help="quick: <= 10 min on 2 CPU cores; cpu: the CPU reproduction "
                     "(<= 90 min); paper: Appendix B, for an accelerator; smoke: toy sizes "
                     "(default quick)")  # fmt: skip
    run.add_argument("--subgoals", default="llm",
                     help="subgoal decomposition: llm (f_dc), hand, noqty, flat, "
                     "remap-0.25, remap-0.5, remap-1.0 (default llm)")  # fmt: skip
    run.add_argument("--out", help="run folder (default runs/<preset>-<subgoals>-seed<seed>)")
    run.add_argument("--seed", type=_non_negative_int, default=0, help="PRNG seed (default 0)")
    run.add_argument(
        "--resume",
        action="store_true",
        help="continue a stage that was interrupted, from its checkpoints",
    )
    run.add_argument("--quiet", action="store_true", help="no progress bars")
    run.add_argument("--devices", type=_at_least_one, default=None,
                     help="data parallel over the first N devices (batches and CEM rollouts "
                     "split, parameters replicated; default: one device, no mesh); on a "
                     "CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N gives N")  # fmt: skip
    multi = run.add_argument_group("several hosts (jax.distributed.initialize)")
    multi.add_argument("--coordinator", help="address:port of process 0")
    multi.add_argument("--num-processes", type=_non_negative_int, help="processes in all")
    multi.add_argument("--process-id", type=int, help="this process's index, from 0")
    run.set_defaults(func=_run)

    evaluate = sub.add_parser("eval", help="evaluate a finished run's agent on a task file")
    evaluate.add_argument("--checkpoint", required=True, help="a finished `scope-jax run` folder")
    evaluate.add_argument(
        "--tasks",
        default=DEFAULT_TASKS,
        help=f"JSONL task file: goal, commands (default {DEFAULT_TASKS})",
    )
    evaluate.add_argument("--out", help="folder for the results (default <checkpoint>/eval)")
    evaluate.set_defaults(func=_eval)

    trace = sub.add_parser("trace", help="print one game of a run's agent as in App. C")
    trace.add_argument("--checkpoint", required=True, help="a finished `scope-jax run` folder")
    trace.add_argument(
        "--game",
        type=_non_negative_int,
        default=0,
        help="game index: in the run's test split, or in --tasks (default 0)",
    )
    trace.add_argument("--tasks", help="a JSONL task file instead of the test split")
    trace.set_defaults(func=_trace)

    params = sub.add_parser("params", help="parameter counts per model for a preset")
    params.add_argument("--preset", choices=list(PRESETS), default="paper")
    params.add_argument(
        "--vocab-size",
        type=_non_negative_int,
        default=None,
        help="vocabulary size (default: the world's tokenizer)",
    )
    params.add_argument("--json", action="store_true", help="print JSON instead of a table")
    params.set_defaults(func=_params)

    presets = sub.add_parser("presets", help="print the presets in full (data, models, budget)")
    presets.add_argument("name", nargs="?", choices=list(PRESETS), help="one preset (default all)")
    presets.set_defaults(func=_presets)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    from scope_jax.training.checkpoint import CheckpointMismatchError

    try:
        return int(args.func(args) or 0)
    except (ConfigError, CheckpointMismatchError) as error:
        # A user can fix these (scope_jax/errors.py): the message, not a traceback, for
        # every command, also where the command itself does not catch them.
        return _error(str(error))
    except KeyboardInterrupt:  # the other commands have nothing to resume
        _settle()
        interrupts.clear()
        print(f"\ninterrupted: `scope-jax {args.command}` stopped", file=sys.stderr)
        return interrupts.EXIT_STATUS


def entry() -> None:
    """The `scope-jax` console command: `main`, then exit with its status.  After an
    interrupt the process ends at once, streams flushed (`os._exit`): every checkpoint is
    whole by then, and tearing the interpreter down while XLA's and orbax's threads are
    still alive has crashed it (SIGSEGV right after the resume hint)."""
    code = main()
    if code == interrupts.EXIT_STATUS:
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
