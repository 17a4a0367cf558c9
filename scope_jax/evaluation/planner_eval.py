"""The expert planner on a task set, executed in the JAX env: the success ceiling.

Until the SCOPE pipeline lands this is the project's main job (`scope-jax plan`).
"""

from __future__ import annotations

import json
import os
import time

import jax
import numpy as np

from scope_jax.env.tasks import load_task_file
from scope_jax.planning.planner import rollout_plan
from scope_jax.world.compiled import default_book, default_world
from scope_jax.world.recipes import display_name

MAX_STEPS = 64


def evaluate_planner(tasks_path: str, max_steps: int = MAX_STEPS) -> dict:
    book, world = default_book(), default_world()
    loaded = load_task_file(tasks_path, book, world.max_commands)
    batch = loaded.stack(book, world)  # refuses a file with no loadable line, by name
    run = jax.jit(jax.vmap(lambda task: rollout_plan(world, task, max_steps)))
    start = time.perf_counter()
    jax.block_until_ready(run(batch))
    compile_and_run = time.perf_counter() - start
    start = time.perf_counter()
    out = jax.block_until_ready(run(batch))
    seconds = time.perf_counter() - start
    solved = np.asarray(out.solved)
    length = np.asarray(out.length)
    invalid = (~np.asarray(out.results.valid) & np.asarray(out.active)).sum()
    games = []
    for k, record in enumerate(loaded.records):
        games.append(
            {
                "line": record.line,
                "goal": display_name(book.items[int(batch.goal[k])]),
                "solved": bool(solved[k]),
                "actions": int(length[k]),
                **{f"meta_{key}": value for key, value in record.meta.items()},
            }
        )
    adapt = [g.get("meta_adapt_gpt35_success") for g in games]
    summary = {
        "tasks": tasks_path,
        "games": len(games),
        "load_errors": loaded.errors,
        "success": float(solved.mean()) if len(games) else 0.0,
        "mean_actions": float(length[solved].mean()) if solved.any() else None,
        "max_actions": int(length.max()) if len(games) else None,
        "invalid_actions": int(invalid),
        "seconds_batched": seconds,
        "seconds_first_call_with_compile": compile_and_run,
        "adapt_gpt35_success": (
            float(np.mean(adapt)) if adapt and all(a is not None for a in adapt) else None
        ),
        "device": str(jax.devices()[0]),
    }
    return {"summary": summary, "games": games}


def format_table(result: dict) -> str:
    s = result["summary"]
    rows = [
        ("games", f"{s['games']}"),
        ("planner success (JAX env)", f"{s['success']:.3f}"),
        ("mean / max actions", f"{s['mean_actions']:.2f} / {s['max_actions']}"),
        ("invalid actions", f"{s['invalid_actions']}"),
        ("wall time, all games batched", f"{s['seconds_batched'] * 1e3:.1f} ms"),
        ("first call incl. compile", f"{s['seconds_first_call_with_compile']:.1f} s"),
    ]
    if s["adapt_gpt35_success"] is not None:
        rows.append(("ADaPT (GPT-3.5) success, same games", f"{s['adapt_gpt35_success']:.3f}"))
    width = max(len(r[0]) for r in rows)
    lines = [f"{'measure':<{width}} | value", f"{'-' * width}-|------"]
    lines += [f"{name:<{width}} | {value}" for name, value in rows]
    return "\n".join(lines)


def write_result(result: dict, out_dir: str) -> str:
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "planner_results.json")
    with open(path, "w") as fp:
        json.dump(result, fp, indent=1)
    with open(os.path.join(out_dir, "planner_results.md"), "w") as fp:
        fp.write(format_table(result) + "\n")
    return path
