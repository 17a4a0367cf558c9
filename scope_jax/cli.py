"""`scope-jax` command line: one subcommand per job. Heavy imports happen inside each
subcommand so `scope-jax --help` answers at once."""

from __future__ import annotations

import argparse
import sys

DEFAULT_TASKS = "../shared/data/adapt_textcraft_test200.jsonl"


def _play(args) -> int:
    from scope_jax.env.tasks import load_task_file
    from scope_jax.text.textenv import TextCraftEnv

    env = TextCraftEnv(strict_commands=args.strict)
    if args.tasks:
        loaded = load_task_file(args.tasks, env.book)
        for error in loaded.errors:
            print(f"warning: {error}", file=sys.stderr)
        match = [r for r in loaded.records if r.line == args.line]
        if not match:
            lines = ", ".join(str(r.line) for r in loaded.records[:10])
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
    import os

    from scope_jax.evaluation.planner_eval import evaluate_planner, format_table, write_result

    if not os.path.exists(args.tasks):
        print(f"error: task file not found: {args.tasks}", file=sys.stderr)
        return 2
    result = evaluate_planner(args.tasks, max_steps=args.max_steps)
    for error in result["summary"]["load_errors"]:
        print(f"warning: {error}", file=sys.stderr)
    print(format_table(result))
    path = write_result(result, args.out)
    print(f"\nper-game results: {path}")
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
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
        type=_positive_int,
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
        "--max-steps", type=_positive_int, default=64, help="step cap per game (default 64)"
    )
    plan.add_argument(
        "--out",
        default="runs/planner",
        help="folder for planner_results.json/.md (default runs/planner)",
    )
    plan.set_defaults(func=_plan)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
