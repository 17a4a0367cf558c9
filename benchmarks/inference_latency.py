"""Wall time per game of the hierarchical agent (greedy manager -> employee <= 8 steps, up
to 10 subgoals, in the true JAX env), one game at a time and batched (1, 8, 64, 200
games of ADaPT's file), for the `cpu` and `paper` model presets, beside the paper's 3.0 s
per game (SCOPE on an A10 GPU) and ADaPT's 164.4 s (GPT-3.5 through an API).

    python benchmarks/inference_latency.py                        # cpu (trained) + paper
    python benchmarks/inference_latency.py --run runs/cpu-llm-seed0 --presets cpu
    python benchmarks/inference_latency.py --quick --output /tmp/latency.json

Parameters: a preset whose `--run` folder holds a finished run of it uses that run's
trained agent (its games end when the goal is crafted); otherwise the parameters are
random-initialised, which is the worst case: an untrained agent solves nothing, so every
game runs its whole budget of subgoals and steps.  Times are after compilation (the
compile time is recorded too), best of `--repeats`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import finish, run_header  # noqa: E402

DEFAULT_OUTPUT = os.path.join(os.path.dirname(__file__), "results", "inference_latency.json")
ADAPT_FILE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..",
                          "shared", "data", "adapt_textcraft_test200.jsonl")  # fmt: skip
PAPER = {"scope_seconds_per_game_a10": 3.0, "adapt_seconds_per_game": 164.4}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="cpu,paper", help="model presets (default cpu,paper)")
    parser.add_argument(
        "--run",
        default="runs/cpu-llm-seed0",
        help="a finished `scope-jax run` folder whose trained agent is timed "
        "for its preset (default runs/cpu-llm-seed0; others: random init)",
    )
    parser.add_argument("--batch-sizes", default="1,8,64,200", help="games per call")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per size (>= 1)")
    parser.add_argument("--tasks", default=ADAPT_FILE, help="JSONL task file (ADaPT's 200)")
    parser.add_argument("--output", default=DEFAULT_OUTPUT)
    parser.add_argument(
        "--quick", action="store_true", help="smoke preset, sizes 1 and 4, one repeat (a smoke run)"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.presets, args.batch_sizes, args.repeats, args.run = "smoke", "1,4", 1, None
    try:
        args.batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    except ValueError:
        parser.error(f"--batch-sizes must be comma-separated integers, got {args.batch_sizes!r}")
    if args.repeats < 1 or min(args.batch_sizes) < 1:
        parser.error("--repeats and --batch-sizes must be >= 1")
    args.presets = [p for p in args.presets.split(",") if p]
    return args


def _agent_for(preset: str, run_folder: str | None, tokenizer):
    """(config, agent params, budget fields, where the parameters came from)."""
    from scope_jax.agents import policies
    from scope_jax.pipeline.budget import Budget
    from scope_jax.pipeline.setup import pipeline_config
    from scope_jax.presets import get_preset

    if run_folder and os.path.exists(os.path.join(run_folder, "run.json")):
        from scope_jax.pipeline.trained import load_run

        with open(os.path.join(run_folder, "run.json")) as fp:
            identity = json.load(fp)
        if get_preset(identity["preset"]).models == preset:
            run = load_run(run_folder)
            return run.config, run.agent, run.budget, f"trained ({run_folder})"
    config = pipeline_config(preset, tokenizer.vocab_size)
    models = policies.Models.from_config(config)
    agent = policies.init_params(models, jax.random.key(0), tokenizer.tables)
    return config, agent, Budget(), "random init (worst case: no game ends early)"


def time_preset(preset: str, args, tasks, tokenizer, world) -> dict:
    from scope_jax.agents import policies
    from scope_jax.evaluation.games import agent_evaluate
    from scope_jax.models.params import count_params
    from scope_jax.pipeline.setup import rollout_models, rollout_width

    config, agent, budget, source = _agent_for(preset, args.run, tokenizer)
    models = rollout_models(config, rollout_width(config, tasks.commands))
    evaluate = agent_evaluate(models, world, tokenizer.tables, budget.subgoal_budget,
                              budget.rollout_steps)  # fmt: skip
    key = jax.random.key(0)
    n_games = int(tasks.goal.shape[0])
    rows = []
    for size in args.batch_sizes:
        size = min(size, n_games)
        batch = jax.tree.map(lambda x, s=size: x[:s], tasks)
        t0 = time.perf_counter()
        compiled = evaluate.lower(agent, key, batch).compile()
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            trace = jax.block_until_ready(compiled(agent, key, batch))
            times.append(time.perf_counter() - t0)
        best = min(times)
        rows.append({
            "games": size,
            "compile_s": compile_s,
            "seconds_best": best,
            "seconds_median": statistics.median(times),
            "seconds_per_game": best / size,
            "games_per_s": size / best,
            "success": float(jax.device_get(trace.success).mean()),
            "mean_subgoals": float(jax.device_get(trace.active).sum(-1).mean()),
        })  # fmt: skip
        print(
            f"{preset:6s} {size:4d} games: {best:8.3f} s  ({best / size:.4f} s/game, "
            f"{size / best:7.1f} games/s, success {rows[-1]['success']:.3f})",
            flush=True,
        )
    params = count_params(config.preset, tokenizer.vocab_size)["total"]
    del policies
    return {"preset": preset, "parameters": source, "parameter_count": params,
            "subgoal_budget": budget.subgoal_budget, "employee_steps": budget.rollout_steps,
            "sizes": rows}  # fmt: skip


def main(argv=None) -> dict:
    args = parse_args(argv)
    from scope_jax.evaluation.games import load_games
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    began = time.perf_counter()
    tokenizer, world, book = default_tokenizer(), default_world(), default_book()
    if os.path.exists(args.tasks):
        tasks, _, _ = load_games(args.tasks, book, world)
        task_source = os.path.relpath(args.tasks)
    else:  # no ADaPT file: 200 generated games (the reference's task sampler)
        from scope_jax.env import tasks as T

        keys = jax.random.split(jax.random.key(0), max(args.batch_sizes))
        goals = jax.numpy.arange(len(keys)) % world.n_goals
        tasks = jax.vmap(lambda k, g: T.sample_task(k, world, g))(keys, goals)
        task_source = "generated"
    result = run_header("inference_latency") | {
        "tasks": task_source,
        "paper": PAPER,
        "presets": [time_preset(p, args, tasks, tokenizer, world) for p in args.presets],
    }
    return finish(result, began, args.output)


if __name__ == "__main__":
    main()
