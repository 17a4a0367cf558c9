"""A finished run folder as a trained agent: what `scope-jax eval`, `scope-jax trace` and the
experiments load (no stage is rerun; each is loaded once from its checkpoint)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from scope_jax import keys
from scope_jax.agents import policies
from scope_jax.errors import ConfigError
from scope_jax.evaluation.games import evaluate_games, game_rows, load_games
from scope_jax.pipeline.budget import Budget, acting
from scope_jax.pipeline.graph import RESULT
from scope_jax.pipeline.run import RUN_FILE, read_run, run_budget
from scope_jax.pipeline.setup import agent_params, pipeline_config, rollout_models, rollout_width
from scope_jax.pipeline.stages import STAGES, run_stages
from scope_jax.presets import get_preset
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.world.compiled import default_book, default_world


class UnfinishedRunError(ConfigError):
    """The folder is not a finished `scope-jax run` (a stage's result is missing)."""


@dataclasses.dataclass
class TrainedRun:
    folder: str
    identity: dict
    config: object
    budget: Budget
    agent: policies.AgentParams
    dataset: object


def trained_agent(config, dataset, out: str, seed: int, budget: Budget) -> policies.AgentParams:
    """The agent of a finished pipeline folder: the stages up to the manager's CEM, loaded."""
    results = run_stages(
        config, dataset, out, seed, budget, ("employee_cem", "manager_cem"), progress=False
    )
    outputs = {name: r.outputs for name, r in results.items()}
    return agent_params(
        outputs["autoencoder"],
        outputs["ewm"]["params"],
        outputs["latents"],
        employee=outputs["employee_cem"],
        manager=outputs["manager_cem"],
    )


def _check_run_file(folder: str, identity: dict) -> None:
    """run.json against what its first stage was trained with: an edited run.json is
    named as the cause, not the trained stages."""
    path = os.path.join(folder, RUN_FILE)
    missing = [k for k in ("preset", "seed", "subgoals") if k not in identity]
    if missing:
        raise ConfigError(f"{path} lacks {', '.join(missing)}; restore it from the run")
    try:
        spec = get_preset(identity["preset"])
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}; restore run.json from the run") from None
    with open(os.path.join(folder, "autoencoder", RESULT)) as fp:
        trained = json.load(fp).get("identity", {})
    implied = {"preset": spec.models, "seed": int(identity["seed"])}
    differs = [(k, trained.get(k), v) for k, v in implied.items() if trained.get(k) != v]
    if differs:
        said = "; ".join(
            f"{k}: run.json implies {v!r}, the trained stages have {t!r}" for k, t, v in differs
        )
        raise ConfigError(
            f"{path} does not describe the run in {folder} ({said}); "
            "restore run.json, the trained stages are intact"
        )


def load_run(folder: str, budget: Budget | None = None) -> TrainedRun:
    """The trained agent of a finished run folder (its stages are loaded, none is rerun).
    `budget`: the one its stages were made with, where that is not its preset's (a folder
    of `experiments/manager_rl.py`'s, whose manager_cem ran with a variant's options)."""
    from scope_jax.data.storage import load_dataset

    identity = read_run(folder)
    if identity is None:
        raise UnfinishedRunError(
            f"{folder} is not a run folder (no {RUN_FILE}); make one with `scope-jax run --out DIR`"
        )
    missing = [s for s in STAGES[:-1] if not os.path.exists(os.path.join(folder, s, RESULT))]
    if missing:
        raise UnfinishedRunError(
            f"the run in {folder} is not finished: stage(s) {', '.join(missing)} have no "
            f"result; finish it with `scope-jax run --preset {identity.get('preset')} --out "
            f"{folder} --resume`"
        )
    _check_run_file(folder, identity)
    if budget is None:
        budget = run_budget(identity["preset"], identity["subgoals"])
    config = pipeline_config(get_preset(identity["preset"]).models)
    dataset = load_dataset(os.path.join(folder, "data"))
    agent = trained_agent(config, dataset, folder, identity["seed"], budget)
    return TrainedRun(folder, identity, config, budget, agent, dataset)


def evaluate_file(run: TrainedRun, path: str, key_seed: int = 0):
    """(summary, per-game rows, load errors, trace, task) of the run's agent on a task file."""
    tokenizer, world, book = default_tokenizer(), default_world(), default_book()
    task, meta, errors = load_games(path, book, world)
    models = rollout_models(run.config, rollout_width(run.config, task.commands))
    key = keys.key_for(key_seed, "evaluation", keys.MEASURE)
    b = run.budget
    summary, trace = evaluate_games(
        models,
        run.agent,
        world,
        tokenizer.tables,
        task,
        key,
        b.subgoal_budget,
        b.rollout_steps,
        decomposition=b.decomposition,
        **acting(b),
    )
    rows = game_rows(trace, meta)
    if all("adapt_gpt35_success" in m for m in meta):
        summary["adapt_gpt35_success"] = float(np.mean([m["adapt_gpt35_success"] for m in meta]))
    return summary, rows, errors, trace, task


def stage_outputs(run: TrainedRun, name: str):
    """The outputs of one finished stage of `run` (e.g. the imitation employee)."""
    results = run_stages(
        run.config,
        run.dataset,
        run.folder,
        run.identity["seed"],
        run.budget,
        (name,),
        progress=False,
    )
    return results[name].outputs


def stage_inputs(folder: str, stage) -> tuple:
    """(run, ctx, inputs) of the finished run in `folder` for a stage module (e.g.
    `scope_jax.pipeline.manager_cem`): the loaded run, the stage context of its own seed and
    the outputs of the stages it needs, loaded as the stage loaded them (nothing retrained:
    `run_stages` loads finished stages)."""
    from scope_jax.pipeline.graph import Context

    run = load_run(folder)
    seed = run.identity["seed"]
    loaded = run_stages(run.config, run.dataset, run.folder, seed, run.budget,
                        stage.STAGE.needs, progress=False)  # fmt: skip
    inputs = {name: loaded[name].outputs for name in stage.STAGE.needs}
    return run, Context(run.config, run.dataset, run.folder, seed, progress=False), inputs
