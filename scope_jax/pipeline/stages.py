"""The stage graph of the SCOPE pipeline, in the order the driver walks it.

    autoencoder -> latents -> ewm -> employee -> employee_cem ─┐
                          └──────> manager ───────────────> manager_cem -> evaluation

Each stage is one module of this package (its docstring says what it trains and measures)
declaring a `STAGE`: its name, the stages it needs, its budget part and the shared budget
fields it reads (`graph.Stage`).  To add a stage: write its module with `run` and `load`,
and insert its `STAGE` here after the stages it needs.
"""

from __future__ import annotations

from collections.abc import Sequence

from scope_jax.pipeline import (
    autoencoder,
    employee,
    employee_cem,
    evaluation,
    ewm,
    latents,
    manager,
    manager_cem,
)
from scope_jax.pipeline.budget import Budget
from scope_jax.pipeline.graph import Context, StageResult, run_graph
from scope_jax.pipeline.setup import pipeline_config

STAGE_GRAPH = (
    autoencoder.STAGE,
    latents.STAGE,
    ewm.STAGE,
    employee.STAGE,
    employee_cem.STAGE,
    manager.STAGE,
    manager_cem.STAGE,
    evaluation.STAGE,
)
STAGES = tuple(s.name for s in STAGE_GRAPH)
IMITATION_STAGES = ("autoencoder", "latents", "ewm", "employee")


def run_stages(
    config,
    dataset,
    out: str,
    seed: int,
    budget: Budget | None = None,
    stages: Sequence[str] = IMITATION_STAGES,
    progress: bool = True,
    on_stage=None,
) -> dict[str, StageResult]:
    """Run (or load, when finished) each of `stages` and the stages they need; returns the
    results of every stage that ran or was loaded, in graph order."""
    budget = Budget() if budget is None else budget
    ctx = Context(pipeline_config(config), dataset, out, int(seed), progress)
    return run_graph(STAGE_GRAPH, ctx, budget, stages, on_stage=on_stage)
