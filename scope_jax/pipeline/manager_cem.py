"""Stage `manager_cem`: CEM in the MWM (each subgoal one employee episode in the EWM) over
train tasks, starting from the imitation manager, with the employee after its CEM frozen.

Before / after: ultimate success of the whole agent on held-out games in the true env.
Outputs: the manager's parameters after CEM (the EMA the rollouts ran).
"""

from __future__ import annotations

import dataclasses
import os

from scope_jax import keys, parallel
from scope_jax.agents import cem
from scope_jax.agents.rollout import held
from scope_jax.data.subgoals import shown_to_true
from scope_jax.pipeline.cem_loop import CEMRun, imitation_tuples, restore_cem
from scope_jax.pipeline.graph import Stage, StageOutput
from scope_jax.pipeline.manager import NAME as IMITATION_STAGE
from scope_jax.pipeline.manager import imitation_set
from scope_jax.pipeline.setup import (
    agent_params,
    rollout_models,
    rollout_width,
    with_ewm_threshold,
)
from scope_jax.pipeline.starts import (
    generated_tasks,
    heldout_games,
    hierarchical_success,
    mwm_success,
    phi0_starts,
    split_tasks,
)
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.training.checkpoint import checkpoint_steps, restore_checkpoint
from scope_jax.training.loops import CHECKPOINT_DIR
from scope_jax.world.compiled import default_world

NAME = "manager_cem"


def cem_config(budget, inputs) -> cem.CEMConfig:
    """The manager's CEM options, with the run's employee step limit and subgoal budget,
    and the EWM's threshold where it is calibrated."""
    config = dataclasses.replace(
        budget.manager_cem.cem, max_steps=budget.rollout_steps, subgoal_budget=budget.subgoal_budget
    )
    return with_ewm_threshold(config, budget, inputs["ewm"])


def train_starts(ctx, world, budget) -> cem.TaskStarts:
    """The train starts of the manager's rollouts (`ManagerCEMBudget.starts`)."""
    part = budget.manager_cem
    if part.starts == "tasks":
        return split_tasks(ctx.dataset, "train", world, part.tasks, ctx.seed_for(NAME))
    if part.starts == "generated":
        return generated_tasks(world, part.tasks, ctx.seed_for(NAME),
                               evaluated_tasks(ctx.dataset, world, budget))  # fmt: skip
    prev, state, *_ = phi0_starts(
        ctx.dataset, world, part.tasks, ctx.seed_for(NAME), "train", budget.decomposition
    )
    return cem.TaskStarts(
        goal=state.task.goal,
        commands=state.task.commands,
        counts=held(state),
        prev_counts=held(prev),
    )


def evaluated_tasks(dataset, world, budget) -> list:
    """Every task the agent is measured on, which generated starts leave out: the held-out
    splits' and the ADaPT file's, read as the evaluation stage reads it (when the budget
    names one)."""
    from scope_jax.evaluation.games import adapt_path, load_games
    from scope_jax.world.compiled import default_book

    tasks = [dataset[split].demos.tasks(world) for split in ("valid", "test")]
    path = adapt_path(budget.evaluation.adapt_file)
    if path is not None:
        tasks.append(load_games(path, default_book(), world)[0])
    return tasks


def _setup(ctx, inputs, budget):
    world = default_world()
    train_tasks = train_starts(ctx, world, budget)
    held_tasks = heldout_games(ctx.dataset, world, ctx.seed, budget)
    config = cem_config(budget, inputs)
    demo_rows = None
    if config.demonstration_share > 0:  # the imitation manager's own train rows
        demo_rows = imitation_set(ctx.config, inputs["latents"], world, budget,
                                  ctx.seed_for(IMITATION_STAGE))  # fmt: skip
    more = () if demo_rows is None else (demo_rows["commands"].ids,)
    models = rollout_models(
        ctx.config, rollout_width(ctx.config, train_tasks.commands, held_tasks.commands, *more)
    )
    demos = None if demo_rows is None else imitation_tuples(demo_rows, models.max_commands)
    init, iteration = cem.make_iteration(
        models,
        world,
        default_tokenizer().tables,
        config,
        "manager",
        mesh=parallel.current_mesh(),
        shown_to_true=shown_to_true(budget.decomposition, world.n_items),
    )
    return models, train_tasks, held_tasks, init(inputs["manager"]), iteration, demos


def _imitation_agent(inputs):
    """The whole agent the stage starts from: the employee after its CEM, the imitation
    manager."""
    return agent_params(
        inputs["autoencoder"],
        inputs["ewm"]["params"],
        inputs["latents"],
        employee=inputs["employee_cem"],
        manager=inputs["manager"],
    )


def _mwm_measurer(ctx, budget, models, held_tasks, config):
    """`agent -> (success, solved)` in the MWM of `config` on the stage's held-out games,
    with the stage's measuring key."""
    tables, world = default_tokenizer().tables, default_world()
    eval_key = ctx.key_for(NAME, keys.MEASURE)
    mapping = shown_to_true(budget.decomposition, world.n_items)
    return lambda agent: mwm_success(
        models, agent, world, tables, config, held_tasks, eval_key, mapping
    )


def _measurer(ctx, inputs, budget, models, held_tasks):
    """The stage's measure of an agent on its held-out games: the true env's success and
    the MWM's on the same games, with one key."""
    tables, world = default_tokenizer().tables, default_world()
    eval_key = ctx.key_for(NAME, keys.MEASURE)
    in_mwm = _mwm_measurer(ctx, budget, models, held_tasks, cem_config(budget, inputs))

    def measure(agent):
        true_env = hierarchical_success(models, agent, world, tables, held_tasks, eval_key, budget)
        # The same games in the MWM: how far the world model's verdict is from the world's.
        mwm, mwm_solved = in_mwm(agent)
        return true_env | {
            "mwm_success": mwm,
            "mwm_solved": mwm_solved,
            "mwm_minus_true_env": mwm - true_env["success"],
        }

    return measure


def world_model_variants(ctx, inputs, budget, variants: dict[str, dict]) -> dict:
    """Where the MWM's verdict departs from the world's, option by option: the imitation
    manager on the stage's held-out games (the same games, key and models as its before
    figure) in the true env (`"true_env"`: the evaluation's measure) and in the MWM of the
    stage's CEM options with each variant's replaced (`{name: {option: value}}`, e.g.
    `{"no_revert": {"revert_unreached": False}}`; `{}` is the stage's own MWM). Returns
    `{"true_env": measure, name: {"mwm_success", "mwm_solved", "options"}}`."""
    models, _, held_tasks, _, _, _ = _setup(ctx, inputs, budget)
    agent = _imitation_agent(inputs)
    tables, world = default_tokenizer().tables, default_world()
    eval_key = ctx.key_for(NAME, keys.MEASURE)
    out = {"true_env": hierarchical_success(models, agent, world, tables, held_tasks,
                                            eval_key, budget)}  # fmt: skip
    base = cem_config(budget, inputs)
    for name, options in variants.items():
        config = dataclasses.replace(base, **options)
        success, solved = _mwm_measurer(ctx, budget, models, held_tasks, config)(agent)
        out[name] = {"mwm_success": success, "mwm_solved": solved,
                     "options": {k: getattr(config, k) for k in options}}  # fmt: skip
    return out


def checkpoint_success(ctx, inputs, budget) -> list[dict]:
    """[{iteration, success, mwm_success, ...}]: the held-out measure of the imitation
    manager (iteration 0) and of the manager of each CEM checkpoint still on disk (the EMA
    its rollouts ran), measured as `run` measures before and after (the same games and
    key), so iteration 0 and the last iteration repeat the stage's own figures."""
    models, _, held_tasks, start_state, _, _ = _setup(ctx, inputs, budget)
    measure = _measurer(ctx, inputs, budget, models, held_tasks)
    agent = _imitation_agent(inputs)
    points = [{"iteration": 0, **measure(agent)}]
    directory = os.path.join(ctx.folder(NAME), CHECKPOINT_DIR)
    for step in checkpoint_steps(directory):
        state, _ = restore_checkpoint(directory, start_state, config=ctx.config.manager,
                                      vocabulary=default_tokenizer().vocab, step=step)  # fmt: skip
        points.append({"iteration": int(step), **measure(agent.replace(manager=state.ema))})
    return points


def run(ctx, inputs, budget) -> StageOutput:
    models, train_tasks, held_tasks, start_state, iteration, demos = _setup(ctx, inputs, budget)
    agent = _imitation_agent(inputs)
    measure = _measurer(ctx, inputs, budget, models, held_tasks)
    loop = CEMRun.for_stage(ctx, NAME, "manager", budget.manager_cem.iterations,
                            ctx.config.manager, cem_config(budget, inputs), budget)  # fmt: skip
    state, metrics = loop.train(
        iteration, start_state, agent, train_tasks, measure, "success", "mwm", demos
    )
    metrics["train_tasks"] = int(train_tasks.goal.shape[0])
    return StageOutput(state.ema, metrics)


def load(ctx, inputs, budget):
    start_state = _setup(ctx, inputs, budget)[3]
    state = restore_cem(
        ctx.folder(NAME), start_state, ctx.config.manager, default_tokenizer().vocab
    )
    return state.ema


STAGE = Stage(
    NAME,
    needs=("autoencoder", "latents", "ewm", "employee_cem", "manager"),
    part="manager_cem",
    reads=("subgoal_budget", "rollout_steps"),
    run=run,
    load=load,
    model="manager",
    about=__doc__.splitlines()[0],
)
