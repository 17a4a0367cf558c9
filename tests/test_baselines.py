"""Table 1's non-manager rows (`evaluation/baselines.py`) with scripted employees in the
true env: a fixed subgoal sequence drives the employee, a zero row proposes nothing, the
random agent is a floor and the planner the ceiling."""

import types

import jax
import jax.numpy as jnp
import numpy as np
from test_rollout import _planner_employee  # tests/ is on sys.path (rootdir conftest)

from scope_jax.agents import policies
from scope_jax.env import tasks
from scope_jax.evaluation import baselines
from scope_jax.evaluation.hierarchical import make_evaluate

MODELS = types.SimpleNamespace(length=30)  # the only field the scripted pieces read


def _games(world, n=8):
    keys = jax.random.split(jax.random.key(3), n)
    return jax.jit(jax.vmap(lambda k, g: tasks.sample_task(k, world, g)))(keys, jnp.arange(n) * 37)


def test_a_fixed_sequence_guides_the_employee_and_a_zero_row_proposes_nothing(world, tokenizer):
    batch = _games(world)
    n = batch.goal.shape[0]
    goal_first = jnp.zeros((n, 4, world.n_items), jnp.int32).at[jnp.arange(n), 0,
                                                                  batch.goal].set(1)  # fmt: skip
    evaluate = jax.jit(make_evaluate(
        world, policies.fixed_sequence_manager(MODELS, tokenizer.tables),
        _planner_employee(world, tokenizer.tables), budget=4, employee_steps=40,
    ))  # fmt: skip
    out = evaluate(jax.random.key(0), batch, goal_first)
    assert np.asarray(out.success).all() and (np.asarray(out.subgoals) == 1).all()
    assert np.asarray(out.ok)[:, 0].all() and not np.asarray(out.ok)[:, 1:].any()
    # The proposal is rendered for the trace: "1 <goal>" in text.
    first = tokenizer.decode(np.asarray(out.tokens)[0, 0])
    assert first.startswith("1 ")
    nothing = evaluate(jax.random.key(0), batch, jnp.zeros_like(goal_first))
    assert not np.asarray(nothing.success).any() and int(np.asarray(nothing.steps).sum()) == 0


def test_games_without_a_sequence_fall_back_to_the_goal(world):
    batch = _games(world, 3)
    goals = np.asarray(batch.goal)
    sequence = np.zeros((2, world.n_items), np.int32)
    sequence[0, 5] = 2
    proposals, covered = baselines.proposals_for(batch, {int(goals[0]): sequence},
                                                 world.n_items, 2)  # fmt: skip
    proposals = np.asarray(proposals)
    assert covered[0] and not covered[1:].any()
    np.testing.assert_array_equal(proposals[0], sequence)
    for b in (1, 2):
        assert (proposals[b, :, goals[b]] == 1).all() and proposals[b].sum() == 2


def test_random_agent_is_a_floor_and_the_planner_a_ceiling(world, tokenizer):
    batch = _games(world)
    floor = baselines.random_agent_success(MODELS, world, tokenizer.tables, batch,
                                           jax.random.key(1), 4, 8)  # fmt: skip
    ceiling = baselines.planner_success(world, batch, 64)
    assert ceiling["success"] == 1.0 and ceiling["invalid_action_rate"] == 0.0
    assert floor["success"] < ceiling["success"]
    assert 0.0 < floor["invalid_action_rate"] <= 1.0 and floor["mean_env_steps"] > 0


def test_each_baseline_row_says_which_games_it_solved(world, tokenizer, monkeypatch):
    # Table 1's claims are tested game by game (experiments/common.paired_bootstrap): every
    # row keeps its per-game outcomes, one '0'/'1' a game in the games' order.  The shapes
    # are those of the tests above (8 games, 4 subgoals), so their programs are reused.
    batch = _games(world)
    n = batch.goal.shape[0]
    floor = baselines.random_agent_success(MODELS, world, tokenizer.tables, batch,
                                           jax.random.key(1), 4, 8)  # fmt: skip
    ceiling = baselines.planner_success(world, batch, 64)
    monkeypatch.setattr(baselines.policies, "employee_fn",
                        lambda *a, **k: _planner_employee(world, tokenizer.tables))  # fmt: skip
    goal_first = jnp.zeros((n, 4, world.n_items), jnp.int32).at[jnp.arange(n), 0,
                                                                  batch.goal].set(1)  # fmt: skip
    goal_first = goal_first.at[0].set(0)  # game 0 gets no proposal: it cannot be solved
    fixed = baselines.fixed_sequence_success(MODELS, None, world, tokenizer.tables, batch,
                                             goal_first, jax.random.key(0), 4, 40)  # fmt: skip
    assert ceiling["solved"] == "1" * n and fixed["solved"] == "0" + "1" * (n - 1)
    for row in (floor, ceiling, fixed):
        assert len(row["solved"]) == row["games"] == n and set(row["solved"]) <= {"0", "1"}
        assert row["solved"].count("1") / n == row["success"]
