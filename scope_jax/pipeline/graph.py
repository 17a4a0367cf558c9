"""The stage graph: what a stage declares, what it is given, and how a finished one is known.

A stage is a `Stage` value in its own module (`pipeline/autoencoder.py`, ...):

    name      its folder under the run's output folder
    needs     the stages whose outputs it reads (they run first)
    part      its own field of `Budget` (`budget.ewm`, ...)
    reads     the shared `Budget` fields it reads (`eval_examples`, `rollout_steps`, ...)
    run       run(ctx, inputs, budget) -> StageOutput: the work, given the outputs of
              `needs` in `inputs`; it writes checkpoints under `ctx.folder(name)`
    load      load(ctx, inputs, budget) -> outputs of a finished stage (its parameters)

Every stage writes `<out>/<name>/result.json` last: its identity (preset, seed, model
config, dataset, budget), measured metrics and wall time, so the file's presence means
"done".  The driver (`pipeline/run.py`) walks the graph in order, loads each finished
stage once, resumes interrupted ones from their checkpoints and refuses a result.json of
another identity (`StageMismatchError`).

The budget a stage's identity covers is derived (`budget_identity`): its own part, the
shared fields it reads, and the same for every stage it needs, transitively, less the
fields it declares itself independent of (the EWM never reads a subgoal, so variants with
other subgoals share it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from scope_jax import keys
from scope_jax.errors import ConfigError
from scope_jax.models.config import ModelsConfig, config_to_dict
from scope_jax.pipeline.budget import Budget, jsonable

RESULT = "result.json"


class StageMismatchError(ConfigError):
    """A finished stage in the output folder was run with another config/budget/seed/data."""


@dataclasses.dataclass
class StageResult:
    name: str
    metrics: dict
    wall_s: float
    skipped: bool
    outputs: Any = None  # what later stages are given: parameters, the latent cache, ...


@dataclasses.dataclass
class StageOutput:
    """What a stage's `run` returns: its outputs for later stages and its metrics."""

    outputs: Any
    metrics: dict


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    needs: tuple[str, ...]
    part: str
    reads: tuple[str, ...]
    run: Callable[..., StageOutput]
    load: Callable[..., Any]
    model: str = "autoencoder"  # the model config of its identity (`ModelsConfig` field)
    independent_of: tuple[str, ...] = ()  # budget fields dropped from its identity
    about: str = ""


@dataclasses.dataclass
class Context:
    """What every stage is given besides its inputs and budget."""

    config: ModelsConfig
    dataset: Any
    out: str
    seed: int
    progress: bool = True

    def folder(self, stage: str) -> str:
        return os.path.join(self.out, stage)

    def seed_for(self, stage: str, purpose: str = keys.TRAIN) -> int:
        return keys.seed_for(self.seed, stage, purpose)

    def key_for(self, stage: str, purpose: str):
        return keys.key_for(self.seed, stage, purpose)


def check_graph(stages: Sequence[Stage]) -> None:
    """Every stage's needs come before it and every name is unique."""
    seen: set[str] = set()
    for stage in stages:
        if stage.name in seen:
            raise ValueError(f"stage {stage.name!r} listed twice")
        missing = [n for n in stage.needs if n not in seen]
        if missing:
            raise ValueError(f"stage {stage.name!r} needs {missing}, not listed before it")
        seen.add(stage.name)


def ancestors(stages: Sequence[Stage], name: str) -> list[str]:
    """`name` and every stage it needs, transitively, in graph order."""
    by_name = {s.name: s for s in stages}
    wanted, todo = set(), [name]
    while todo:
        current = todo.pop()
        if current not in wanted:
            wanted.add(current)
            todo.extend(by_name[current].needs)
    return [s.name for s in stages if s.name in wanted]


def budget_identity(stages: Sequence[Stage], name: str, budget: Budget) -> dict:
    """The budget a stage's result depends on (see the module docstring)."""
    by_name = {s.name: s for s in stages}
    dropped = set(by_name[name].independent_of)
    out: dict = {}
    for stage_name in ancestors(stages, name):
        stage = by_name[stage_name]
        part = jsonable(getattr(budget, stage.part), identity=True)
        if part:
            out[stage.part] = part
        for field in stage.reads:
            if field not in dropped:
                out[field] = jsonable(getattr(budget, field), identity=True)
    return out


def dataset_identity(dataset) -> dict:
    files = dataset.manifest.get("files", {})
    digest = hashlib.sha256(
        json.dumps({k: v.get("sha256") for k, v in files.items()}, sort_keys=True).encode()
    ).hexdigest()[:16]
    return {
        "seed": dataset.manifest.get("seed"),
        "sizes": dataset.manifest.get("sizes"),
        "files": digest,
    }


def identity(stages: Sequence[Stage], stage: Stage, ctx: Context, budget: Budget) -> dict:
    by_name = {s.name: s for s in stages}
    return {
        "stage": stage.name,
        "seed": int(ctx.seed),
        "preset": ctx.config.preset,
        "config": config_to_dict(getattr(ctx.config, stage.model)),
        "autoencoder": config_to_dict(ctx.config.autoencoder),
        # The models of every stage it needs: a change to the EWM's config invalidates the
        # CEM stages that roll out in it.
        "upstream_models": {
            n: config_to_dict(getattr(ctx.config, by_name[n].model))
            for n in ancestors(stages, stage.name)
        },
        "budget": budget_identity(stages, stage.name, budget),
        "dataset": dataset_identity(ctx.dataset),
    }


def finished(folder: str, found_identity: dict) -> dict | None:
    """The stage's result if it finished with this identity; None if it did not finish."""
    path = os.path.join(folder, RESULT)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as fp:
            result = json.load(fp)
    except (OSError, ValueError) as error:
        raise ConfigError(
            f"{path} cannot be read ({error}); delete {folder} to rerun that stage"
        ) from None
    if result.get("identity") != found_identity:
        found = result.get("identity", {})
        differing = sorted(k for k in found_identity if found.get(k) != found_identity[k])
        raise StageMismatchError(
            f"{path} was written by a {found_identity['stage']} run with another "
            f"{', '.join(differing)}; use another output folder or delete {folder}"
        )
    return result


def json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_result(folder: str, found_identity: dict, metrics: dict, wall_s: float) -> dict:
    result = {
        "identity": found_identity,
        "metrics": metrics,
        "wall_s": wall_s,
        "load_average": list(os.getloadavg()),
    }
    tmp = os.path.join(folder, RESULT + ".partial")
    with open(tmp, "w") as fp:
        json.dump(result, fp, indent=2, sort_keys=True, default=json_default)
        fp.write("\n")
    os.replace(tmp, os.path.join(folder, RESULT))
    return result


def run_graph(
    stages: Sequence[Stage],
    ctx: Context,
    budget: Budget,
    wanted: Sequence[str] | None = None,
    on_stage=None,
) -> dict[str, StageResult]:
    """Run (or load, when finished) the `wanted` stages and every stage they need, in graph
    order; each stage's inputs are the outputs of its needs, computed or loaded once."""
    check_graph(stages)
    names = [s.name for s in stages]
    wanted = names if wanted is None else list(wanted)
    unknown = [n for n in wanted if n not in names]
    if unknown:
        raise ConfigError(f"unknown stage(s) {', '.join(unknown)}; valid: {', '.join(names)}")
    todo = set().union(*(ancestors(stages, n) for n in wanted)) if wanted else set()
    results: dict[str, StageResult] = {}
    for stage in stages:
        if stage.name not in todo:
            continue
        if on_stage is not None:
            on_stage(stage.name)
        inputs = {n: results[n].outputs for n in stage.needs}
        folder = ctx.folder(stage.name)
        found_identity = identity(stages, stage, ctx, budget)
        began = time.perf_counter()
        done = finished(folder, found_identity)
        if done is not None:
            outputs = stage.load(ctx, inputs, budget)
            results[stage.name] = StageResult(
                stage.name, done["metrics"], done["wall_s"], True, outputs
            )
            continue
        os.makedirs(folder, exist_ok=True)
        stale = os.path.join(folder, RESULT + ".partial")  # a result cut by a killed run
        if os.path.exists(stale):
            os.remove(stale)
        produced = stage.run(ctx, inputs, budget)
        wall = time.perf_counter() - began
        write_result(folder, found_identity, produced.metrics, wall)
        results[stage.name] = StageResult(
            stage.name, produced.metrics, wall, False, produced.outputs
        )
    return {n: results[n] for n in names if n in results}
