"""Stage `evaluation`: the trained hierarchical agent in the true env.

Sets: the generated test split (games never seen in training) and ADaPT's 200 games (or
any file of that format, `budget.evaluation.adapt_file`).  Per set: the paper's metrics,
wall time per game batched and single, one JSON line per game (beside ADaPT's own result
when the file has one), and a sample of games replayed as text through
`scope_jax.TextCraftEnv` and the reference env (`evaluation.games`).
"""

from __future__ import annotations

import json
import os

import numpy as np

from scope_jax import keys
from scope_jax.env.types import Task
from scope_jax.evaluation.baselines import random_agent_success
from scope_jax.evaluation.games import (
    adapt_path,
    as_task,
    evaluate_games,
    game_rows,
    load_games,
    replay_in_text_envs,
)
from scope_jax.evaluation.reports import goal_coverage, plan_lengths, set_report
from scope_jax.pipeline.budget import acting
from scope_jax.pipeline.graph import Stage, StageOutput, json_default
from scope_jax.pipeline.setup import agent_params, rollout_models, rollout_width
from scope_jax.pipeline.starts import split_tasks
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.world.compiled import default_book, default_world

NAME = "evaluation"
REPLAY_SAMPLE = 8  # games per set replayed through the text envs


def _write_jsonl(path: str, rows: list[dict]) -> None:
    tmp = path + ".partial"
    with open(tmp, "w") as fp:
        fp.writelines(json.dumps(r, default=json_default) + "\n" for r in rows)
    os.replace(tmp, path)


def test_games(dataset, world, seed: int, n: int | None) -> Task:
    """The stage's generated test games for a run of `seed`: `n` tasks of the dataset's test
    split (all with None), drawn with the stage's held-out seed, in the order the stage plays
    them (and writes `test_games.jsonl`)."""
    return as_task(split_tasks(dataset, "test", world, n, keys.seed_for(seed, NAME, keys.HELDOUT)))


def run(ctx, inputs, budget) -> StageOutput:
    agent = agent_params(
        inputs["autoencoder"],
        inputs["ewm"]["params"],
        inputs["latents"],
        employee=inputs["employee_cem"],
        manager=inputs["manager_cem"],
    )
    tokenizer, world, book = default_tokenizer(), default_world(), default_book()
    folder = ctx.folder(NAME)
    sets: dict[str, tuple[Task, list[dict] | None]] = {}
    test_task = test_games(ctx.dataset, world, ctx.seed, budget.evaluation.test_games)
    # Each game's goal in its row, as the ADaPT rows have theirs: two runs' rows can then
    # be checked to be the same games before they are compared game by game.
    goals = [{"goal": book.items[int(g)]} for g in np.asarray(test_task.goal)]
    sets["test"] = (test_task, goals)
    load_errors = {}
    path = adapt_path(budget.evaluation.adapt_file)
    if path is not None:
        task, meta, errors = load_games(path, book, world)
        sets["adapt"] = (task, meta)
        load_errors["adapt"] = errors
    width = rollout_width(ctx.config, *(t.commands for t, _ in sets.values()))
    models = rollout_models(ctx.config, width)
    key = ctx.key_for(NAME, keys.MEASURE)
    train_goals = {int(g) for g in np.asarray(ctx.dataset["train"].demos.tasks(world).goal)}
    metrics: dict = {"sets": {}, "load_errors": load_errors}
    for set_name, (task, meta) in sets.items():
        summary, trace = evaluate_games(
            models,
            agent,
            world,
            tokenizer.tables,
            task,
            key,
            budget.subgoal_budget,
            budget.rollout_steps,
            decomposition=budget.decomposition,
            **acting(budget),
        )
        rows = game_rows(trace, meta)
        _write_jsonl(os.path.join(folder, f"{set_name}_games.jsonl"), rows)
        n = len(rows)
        sample = np.unique(np.linspace(0, n - 1, min(REPLAY_SAMPLE, n)).astype(int))
        summary["text_replay"] = replay_in_text_envs(trace, task, sample, tokenizer, book)
        if meta is not None and all("adapt_gpt35_success" in m for m in meta):
            adapt = np.array([m["adapt_gpt35_success"] for m in meta], bool)
            ours = np.array([r["success"] for r in rows], bool)
            summary["adapt_gpt35_success"] = float(adapt.mean())
            summary["both_succeed"] = float((adapt & ours).mean())
            summary["only_ours"] = float((ours & ~adapt).mean())
            summary["only_adapt"] = float((adapt & ~ours).mean())
        # Where the agent wins and loses, beside the random agent at the same budget.
        lengths = plan_lengths(world, task)
        summary["report"] = set_report(trace, lengths)
        summary["random_agent"] = random_agent_success(
            models,
            world,
            tokenizer.tables,
            task,
            key,
            budget.subgoal_budget,
            budget.rollout_steps,
            lengths,
        )
        # Games whose goal training never shows, and the figure over distinct instances:
        # the split by task instance can put one task's ~50 copies into a set.
        summary["report"]["goal_coverage"] = goal_coverage(
            trace.success, task.goal, task.commands, train_goals
        )
        random_solved = [c == "1" for c in summary["random_agent"]["solved"]]
        summary["random_agent"]["goal_coverage"] = goal_coverage(
            random_solved, task.goal, task.commands, train_goals
        )
        metrics["sets"][set_name] = summary
    return StageOutput(None, metrics)


def load(ctx, inputs, budget):
    del ctx, inputs, budget


STAGE = Stage(
    NAME,
    needs=("autoencoder", "latents", "ewm", "employee_cem", "manager_cem"),
    part="evaluation",
    reads=("subgoal_budget", "rollout_steps"),
    run=run,
    load=load,
    model="employee",
    about=__doc__.splitlines()[0],
)
