"""Employee / manager rollouts with scripted policies in the true env."""

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.agents import rollout
from scope_jax.env import core, tasks
from scope_jax.env.types import Action, ActionKind
from scope_jax.planning.planner import plan_next_action
from scope_jax.text.render import render_action


def _planner_employee(world, tables, garbage_first=False):
    def employee(key, view):
        state = core.reset(
            world,
            tasks.Task(view.goal, view.commands, jnp.sum(view.commands >= 0).astype(jnp.int32)),
        )
        state = state.replace(counts=view.counts, present=view.counts > 0)
        action = plan_next_action(world, state)
        if garbage_first:  # an invalid action on the first of the two attempts
            bad = Action.make(ActionKind.UNPARSEABLE, width=action.inputs.shape[0])
            action = jax.tree.map(
                lambda b, a: jnp.where(jax.random.bernoulli(key, 0.5), b, a), bad, action
            )
        return render_action(tables, action, 30), action

    return employee


def _goal_manager(world):
    def manager(key, view):
        target = jnp.zeros(world.n_items, jnp.int32).at[view.goal].set(1)
        return jnp.zeros(30, jnp.int32), target, target, jnp.bool_(True)

    return manager


def test_planner_employee_reaches_the_goal_as_one_subgoal(world, tokenizer):
    tables = tokenizer.tables
    keys = jax.random.split(jax.random.key(0), 16)
    batch = jax.jit(jax.vmap(lambda k, g: tasks.sample_task(k, world, g)))(
        keys, jnp.arange(16) * 20
    )
    run = jax.jit(
        jax.vmap(
            lambda k, t: rollout.manager_rollout(
                k,
                _goal_manager(world),
                _planner_employee(world, tables),
                rollout.env_transition(world),
                core.reset(world, t),
                budget=4,
                employee_steps=40,
            )
        )
    )
    out = run(keys, batch)
    assert np.asarray(out.success).all()
    assert (np.asarray(out.subgoals) == 1).all() and (np.asarray(out.invalid) == 0).all()


def test_employee_stops_at_the_subgoal_and_counts_retries(world, tokenizer, book):
    tables = tokenizer.tables
    task = tasks.make_task(
        book,
        world,
        "stick",
        ["craft 4 stick using 2 planks", "craft 4 oak planks using 1 oak logs"],
    )
    start = core.reset(world, task)
    planks = book.items.index("minecraft:oak_planks")
    subgoal = jnp.zeros(world.n_items, jnp.int32).at[planks].set(4)
    trace = jax.jit(
        lambda k: rollout.employee_rollout(
            k,
            _planner_employee(world, tables),
            rollout.env_transition(world),
            start,
            start,
            subgoal,
            subgoal,
            max_steps=8,
        )
    )(jax.random.key(1))
    assert bool(trace.reached)
    assert np.asarray(trace.active).tolist() == [True, True] + [False] * 6
    assert int(trace.steps) == 2 and int(trace.final_state.counts[planks]) == 4
    noisy = jax.jit(
        jax.vmap(
            lambda k: rollout.employee_rollout(
                k,
                _planner_employee(world, tables, garbage_first=True),
                rollout.env_transition(world),
                start,
                start,
                subgoal,
                subgoal,
                max_steps=8,
            )
        )
    )(jax.random.split(jax.random.key(2), 64))
    # Each garbage first attempt is retried (a retry is garbage half the time too): every
    # failed attempt counts as invalid and as a step, so a game that reaches the planks
    # took its 2 valid steps plus its invalid ones; a retry follows exactly one failed
    # first attempt, so the invalid attempts are the retries plus the retries that failed.
    retried = np.asarray(noisy.retried).sum(1)
    invalid, steps = np.asarray(noisy.invalid), np.asarray(noisy.steps)
    reached = np.asarray(noisy.reached)
    assert retried.max() > 0 and (invalid > retried).any()
    assert (steps[reached] == 2 + invalid[reached]).all()
    assert (invalid >= retried).all() and (steps >= 2 + retried).all()
    assert reached.mean() > 0.9


def test_hierarchical_evaluation_summarizes_a_batch(world, tokenizer, book, adapt_path):
    from scope_jax.evaluation.hierarchical import make_evaluate, timed_evaluation

    loaded = tasks.load_task_file(adapt_path, book)
    batch = jax.tree.map(lambda x: x[:12], loaded.stack(book, world))
    employee = _planner_employee(world, tokenizer.tables)
    evaluate = make_evaluate(world, _goal_manager(world), employee, budget=3, employee_steps=32)
    summary, trace = timed_evaluation(evaluate, jax.random.key(0), batch)
    assert summary["games"] == 12 and summary["success"] == 1.0
    assert summary["subgoal_success"] == 1.0 and summary["subgoals_per_game"] == 1.0
    assert summary["invalid_action_rate"] == 0.0
    lengths = np.asarray(trace.steps)
    assert 1 <= lengths.min() and lengths.max() <= 32
