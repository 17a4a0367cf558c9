"""Stage `employee_cem`: CEM in the EWM from train Φ0 starts (`agents.cem`), starting from
the imitation employee.

With `EmployeeCEMBudget.recovery_share` > 0 (an option, not the paper's), that share of the
starts is where the imitation employee itself gets stuck on train games
(`starts.recovery_starts`), found in the EWM before the first iteration.

Before / after: greedy subgoal success from held-out Φ0 starts in the true env (starts that
already hold their subgoal are left out).  Outputs: the employee's parameters after CEM
(the EMA the rollouts ran).
"""

from __future__ import annotations

from scope_jax import keys, parallel
from scope_jax.agents import cem
from scope_jax.pipeline.cem_loop import CEMRun, imitation_tuples, restore_cem
from scope_jax.pipeline.employee import NAME as IMITATION_STAGE
from scope_jax.pipeline.employee import imitation_set
from scope_jax.pipeline.graph import Stage, StageOutput
from scope_jax.pipeline.setup import (
    agent_params,
    rollout_models,
    rollout_width,
    with_ewm_threshold,
)
from scope_jax.pipeline.starts import (
    employee_starts,
    employee_subgoal_success,
    heldout_employee_starts,
    phi0_starts,
    recovery_games,
    recovery_starts,
    with_recovery,
)
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.world.compiled import default_world

NAME = "employee_cem"
RECOVERY = "recovery"  # the key purpose of the recovery starts' games (an option)


def cem_config(budget, inputs) -> cem.CEMConfig:
    """The employee's CEM options, with the EWM's threshold where it is calibrated."""
    return with_ewm_threshold(budget.employee_cem.cem, budget, inputs["ewm"])


def _setup(ctx, inputs, budget):
    world = default_world()
    train_starts = employee_starts(
        phi0_starts(
            ctx.dataset,
            world,
            budget.employee_cem.starts,
            ctx.seed_for(NAME),
            "train",
            budget.decomposition,
            exclude_held=True,
        )
    )
    held_starts = heldout_employee_starts(ctx.dataset, world, ctx.seed, budget)
    config = cem_config(budget, inputs)
    demo_rows = None
    if config.demonstration_share > 0:  # the imitation employee's own train rows
        demo_rows = imitation_set(
            ctx.config, inputs["latents"], budget, ctx.seed_for(IMITATION_STAGE)
        )
    more = () if demo_rows is None else (demo_rows["commands"].ids,)
    part = budget.employee_cem
    if part.recovery_share > 0:  # the recovery games' commands reach the policy too
        more += (recovery_games(ctx.dataset, world, part.recovery_games,
                                ctx.seed_for(NAME, RECOVERY))[1].commands,)  # fmt: skip
    width = rollout_width(ctx.config, train_starts.commands, held_starts.commands, *more)
    models = rollout_models(ctx.config, width)
    demos = None if demo_rows is None else imitation_tuples(demo_rows, models.max_commands)
    init, iteration = cem.make_iteration(
        models,
        world,
        default_tokenizer().tables,
        config,
        "employee",
        mesh=parallel.current_mesh(),
    )
    return models, train_starts, held_starts, init(inputs["employee"]), iteration, demos


def run(ctx, inputs, budget) -> StageOutput:
    models, train_starts, held_starts, start_state, iteration, demos = _setup(ctx, inputs, budget)
    tables, world = default_tokenizer().tables, default_world()
    agent = agent_params(
        inputs["autoencoder"],
        inputs["ewm"]["params"],
        inputs["latents"],
        employee=inputs["employee"],
    )
    eval_key = ctx.key_for(NAME, keys.MEASURE)

    def measure(agent):
        return employee_subgoal_success(
            models,
            agent,
            tables,
            world,
            held_starts,
            eval_key,
            budget.rollout_steps,
            budget.sampled_retry,
        )

    part = budget.employee_cem
    recovery = None
    if part.recovery_share > 0:
        found, recovery = recovery_starts(
            ctx.dataset, models, agent, world, tables, cem_config(budget, inputs), budget,
            part.recovery_games, ctx.seed_for(NAME, RECOVERY), ctx.key_for(NAME, RECOVERY),
        )  # fmt: skip
        train_starts = with_recovery(train_starts, found, part.recovery_share,
                                     ctx.seed_for(NAME, RECOVERY))  # fmt: skip
    loop = CEMRun.for_stage(ctx, NAME, "employee", part.iterations,
                            ctx.config.employee, cem_config(budget, inputs), budget)  # fmt: skip
    state, metrics = loop.train(
        iteration, start_state, agent, train_starts, measure, "subgoal_success", "ewm", demos
    )
    metrics["train_starts"] = int(train_starts.goal.shape[0])
    if recovery is not None:
        metrics["recovery"] = recovery
    return StageOutput(state.ema, metrics)


def load(ctx, inputs, budget):
    start_state = _setup(ctx, inputs, budget)[3]
    state = restore_cem(
        ctx.folder(NAME), start_state, ctx.config.employee, default_tokenizer().vocab
    )
    return state.ema


STAGE = Stage(
    NAME,
    needs=("autoencoder", "latents", "ewm", "employee"),
    part="employee_cem",
    reads=("eval_starts", "rollout_steps"),
    run=run,
    load=load,
    model="employee",
    about=__doc__.splitlines()[0],
)
