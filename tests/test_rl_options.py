"""The options that move the rollouts, the CEM and the EWM towards the paper's method, each
on a tiny hand-made case that shows what it does (and that its default is the old
behaviour): sampled retry, proposal resampling, the MWM's revert, manager starts from
given inventories, the kept-failure weight, the CEM on the imitation loss, the EWM's
acceptance threshold / applied validity / class weight / calibration, the rollouts'
explicit contracts."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers.cem_setup import small_setup  # tests/ is on sys.path (rootdir conftest)

from scope_jax.agents import cem, policies, rollout
from scope_jax.env import core, tasks
from scope_jax.env.types import Action, ActionKind
from scope_jax.models.config import EWMConfig
from scope_jax.models.ewm import EWM, EWMInputs, calibrate_threshold
from scope_jax.text.render import render_action
from scope_jax.training.steps import policy_training

STICK_COMMANDS = ["craft 4 stick using 2 planks", "craft 4 oak planks using 1 oak logs"]


@pytest.fixture(scope="module")
def stick(book, world):
    """The stick task, item ids, and scripted actions of it."""
    task = tasks.make_task(book, world, "stick", STICK_COMMANDS)
    ids = {n: book.items.index(f"minecraft:{n}") for n in ("oak_logs", "oak_planks", "stick")}
    get_log = Action.make(ActionKind.GET, ids["oak_logs"], 1)
    craft_planks = Action.make(ActionKind.CRAFT, ids["oak_planks"], 4, [ids["oak_logs"]], [1])
    return task, ids, get_log, craft_planks


def _scripted(tables, action, deterministic=False, sampler=None):
    """An employee that always plays `action`."""
    tokens = render_action(tables, action, 30)
    return rollout.Employee(lambda key, view: (tokens, action), deterministic=deterministic,
                            sampler=sampler)  # fmt: skip


# -- 1. The retry ----------------------------------------------------------------------


def test_a_greedy_employee_retries_with_a_sample_only_under_sampled_retry(world, tokenizer,
                                                                          stick):  # fmt: skip
    task, ids, get_log, craft_planks = stick
    tables = tokenizer.tables
    start = core.reset(world, task)  # empty: the craft fails, the get succeeds
    greedy = _scripted(tables, craft_planks, deterministic=True,
                       sampler=_scripted(tables, get_log))  # fmt: skip
    subgoal = jnp.zeros(world.n_items, jnp.int32).at[ids["stick"]].set(1)  # never reached

    def run(sampled_retry):
        return jax.jit(lambda k: rollout.employee_rollout(
            k, greedy, rollout.env_transition(world), start, start, subgoal, subgoal,
            max_steps=1, sampled_retry=sampled_retry))(jax.random.key(0))  # fmt: skip

    default, sampled = run(False), run(True)
    # Default: the retry is the failed craft again (counted, never computed).
    assert bool(default.retried[0]) and not bool(default.valid[0])
    assert int(default.steps) == 2 and int(default.invalid) == 2
    assert int(default.final_state.counts[ids["oak_logs"]]) == 0
    # Sampled retry: the second attempt is the sampler's get, which succeeds.
    assert bool(sampled.retried[0]) and bool(sampled.valid[0])
    assert int(sampled.steps) == 2 and int(sampled.invalid) == 1
    assert int(sampled.final_state.counts[ids["oak_logs"]]) == 1
    get_tokens = np.asarray(render_action(tables, get_log, 30))
    assert (np.asarray(sampled.tokens[0]) == get_tokens).all()


def test_sampled_retry_needs_a_sampler(world, tokenizer, stick):
    task, ids, _, craft_planks = stick
    start = core.reset(world, task)
    greedy = _scripted(tokenizer.tables, craft_planks, deterministic=True)
    with pytest.raises(ValueError, match="sampler"):
        rollout.employee_rollout(jax.random.key(0), greedy, rollout.env_transition(world),
                                 start, start, start.counts, start.counts, max_steps=1,
                                 sampled_retry=True)  # fmt: skip


def _manager(world, subgoal_counts, deterministic=False, sampler=None):
    def propose(key, view):
        return jnp.zeros(30, jnp.int32).at[0].set(subgoal_counts.argmax() + 5), \
            subgoal_counts, subgoal_counts, jnp.bool_(True)  # fmt: skip

    return rollout.Manager(propose, deterministic=deterministic, sampler=sampler)


def test_an_already_held_proposal_is_resampled_only_when_asked(world, tokenizer, stick):
    task, ids, _, craft_planks = stick
    log = jnp.zeros(world.n_items, jnp.int32).at[ids["oak_logs"]].set(1)
    start = core.state_from_counts(world, task, log)  # the log is held from the start
    planks = jnp.zeros(world.n_items, jnp.int32).at[ids["oak_planks"]].set(4)
    greedy = _manager(world, log, deterministic=True, sampler=_manager(world, planks))
    employee = _scripted(tokenizer.tables, craft_planks)

    def run(resample):
        return jax.jit(lambda k: rollout.manager_rollout(
            k, greedy, employee, rollout.env_transition(world), start, budget=2,
            employee_steps=2, resample_proposals=resample))(jax.random.key(0))  # fmt: skip

    default, resampled = run(False), run(True)
    # Default: the held log is proposed again and again; nothing is done.
    assert np.asarray(default.already_held).tolist() == [True, True]
    assert not np.asarray(default.resampled).any() and int(default.steps) == 0
    assert int(default.final_state.counts[ids["oak_planks"]]) == 0
    # Resampled: the sampler's planks replace it and the employee crafts them.
    assert bool(resampled.resampled[0]) and not bool(resampled.already_held[0])
    assert bool(resampled.reached[0])
    assert int(resampled.final_state.counts[ids["oak_planks"]]) >= 4
    with pytest.raises(ValueError, match="sampler"):
        rollout.manager_rollout(jax.random.key(0), _manager(world, log, deterministic=True),
                                employee, rollout.env_transition(world), start, budget=1,
                                resample_proposals=True)  # fmt: skip


def test_a_proposal_repeating_a_stalled_one_is_resampled_only_when_asked(world, tokenizer,
                                                                        stick):  # fmt: skip
    task, ids, get_log, craft_planks = stick
    start = core.reset(world, task)  # empty: crafting planks fails, getting a log works
    stick_goal = jnp.zeros(world.n_items, jnp.int32).at[ids["stick"]].set(1)
    planks = jnp.zeros(world.n_items, jnp.int32).at[ids["oak_planks"]].set(4)
    greedy = _manager(world, stick_goal, deterministic=True, sampler=_manager(world, planks))

    def run(action, repeats):
        employee = _scripted(tokenizer.tables, action)
        return jax.jit(lambda k: rollout.manager_rollout(
            k, greedy, employee, rollout.env_transition(world), start, budget=3,
            employee_steps=1, resample_repeats=repeats))(jax.random.key(0))  # fmt: skip

    proposed = lambda trace: np.asarray(trace.tokens[:, 0]).tolist()  # noqa: E731
    stick_token, planks_token = int(stick_goal.argmax()) + 5, int(planks.argmax()) + 5
    # Default: the stick the employee cannot make is proposed to the end of the budget.
    default = run(craft_planks, False)
    assert proposed(default) == [stick_token] * 3 and not np.asarray(default.resampled).any()
    # Redrawn: the second stick repeats the first, which stalled (nothing changed), so the
    # sampler's planks replace it; the third stick no longer repeats the last (planks).
    redrawn = run(craft_planks, True)
    assert proposed(redrawn) == [stick_token, planks_token, stick_token]
    assert np.asarray(redrawn.resampled).tolist() == [False, True, False]
    # An unreached subgoal whose episode changed the inventory (a log got) is no stall.
    progressing = run(get_log, True)
    assert not np.asarray(progressing.reached).any()
    assert not np.asarray(progressing.resampled).any()
    with pytest.raises(ValueError, match="resample_repeats: the deterministic manager"):
        rollout.manager_rollout(jax.random.key(0), _manager(world, planks, deterministic=True),
                                _scripted(tokenizer.tables, get_log),
                                rollout.env_transition(world), start, budget=1,
                                resample_repeats=True)  # fmt: skip


# -- 2. The MWM's revert ---------------------------------------------------------------


def test_an_unreached_subgoal_returns_the_start_state_only_in_the_reverting_mwm(
        world, tokenizer, stick):  # fmt: skip
    task, ids, get_log, _ = stick
    start = core.reset(world, task)
    stick_goal = jnp.zeros(world.n_items, jnp.int32).at[ids["stick"]].set(1)
    manager = _manager(world, stick_goal)  # a subgoal the log-getting employee never reaches
    employee = _scripted(tokenizer.tables, get_log)

    def run(revert):
        return jax.jit(lambda k: rollout.manager_rollout(
            k, manager, employee, rollout.env_transition(world), start, budget=2,
            employee_steps=3, revert_unreached=revert))(jax.random.key(0))  # fmt: skip

    kept, reverted = run(False), run(True)
    assert not np.asarray(kept.reached).any() and not np.asarray(reverted.reached).any()
    # The true env (the evaluation's default) keeps the logs the episodes got ...
    assert int(kept.final_state.counts[ids["oak_logs"]]) == 6
    # ... the MWM returns the initial state after each unreached subgoal; steps still count.
    assert (np.asarray(rollout.held(reverted.final_state)) == 0).all()
    assert int(reverted.steps) == int(kept.steps) == 6
    assert (np.asarray(reverted.view.counts) == 0).all()


def test_the_revert_returns_the_state_before_the_missed_episode_not_an_empty_one(
        world, tokenizer, stick):  # fmt: skip
    """From a held inventory (4 planks), a reached subgoal (2 logs) then a missed one (the
    stick, while the employee only gets logs): the reverting MWM ends where the missed
    episode began (4 planks, 2 logs), not at the empty inventory nor at the game's start
    (4 planks alone); the true env keeps the missed episode's logs too (5)."""
    task, ids, get_log, _ = stick
    planks = jnp.zeros(world.n_items, jnp.int32).at[ids["oak_planks"]].set(4)
    start = core.state_from_counts(world, task, planks)
    logs = jnp.zeros(world.n_items, jnp.int32).at[ids["oak_logs"]].set(2)
    stick_goal = jnp.zeros(world.n_items, jnp.int32).at[ids["stick"]].set(1)
    fixed = jnp.stack([logs, stick_goal])

    def propose(key, view, subgoal):
        del key, view
        return jnp.zeros(30, jnp.int32), subgoal, subgoal, jnp.any(subgoal > 0)

    manager = rollout.Manager(propose, deterministic=True)
    employee = _scripted(tokenizer.tables, get_log)

    def run(revert):
        return jax.jit(lambda k: rollout.manager_rollout(
            k, manager, employee, rollout.env_transition(world), start, budget=2,
            employee_steps=3, proposals=fixed,
            revert_unreached=revert))(jax.random.key(0))  # fmt: skip

    kept, reverted = run(False), run(True)
    assert np.asarray(kept.reached).tolist() == [True, False]
    assert np.asarray(reverted.reached).tolist() == [True, False]
    held = lambda trace: {  # noqa: E731
        n: int(trace.final_state.counts[i]) for n, i in ids.items() if trace.final_state.present[i]
    }
    assert held(kept) == {"oak_logs": 5, "oak_planks": 4}
    assert held(reverted) == {"oak_logs": 2, "oak_planks": 4}
    assert int(reverted.steps) == int(kept.steps) == 5


def test_a_reached_subgoal_is_kept_by_the_reverting_mwm(world, tokenizer, stick):
    task, ids, get_log, _ = stick
    start = core.reset(world, task)
    log = jnp.zeros(world.n_items, jnp.int32).at[ids["oak_logs"]].set(1)
    trace = rollout.manager_rollout(jax.random.key(0), _manager(world, log),
                                    _scripted(tokenizer.tables, get_log),
                                    rollout.env_transition(world), start, budget=1,
                                    employee_steps=3, revert_unreached=True)  # fmt: skip
    assert bool(trace.reached[0]) and int(trace.final_state.counts[ids["oak_logs"]]) == 1


# -- 3. Manager starts from given inventories -----------------------------------------


@pytest.fixture(scope="module")
def small(tokenizer, world):
    models, agent, starts, task_starts = small_setup(tokenizer, world, "smoke", 2)
    return models, agent, starts, task_starts, tokenizer.tables


def test_a_subset_of_games_given_the_batchs_keys_plays_as_it_did_in_the_batch(small, world):
    """Per-game keys (`hierarchical.game_keys`): the random agent on games 0 and 2 of a
    batch, given the batch's keys at those games, plays them as in the batch; given one
    key instead, the games get other draws."""
    from scope_jax.evaluation.baselines import random_employee
    from scope_jax.evaluation.games import as_task
    from scope_jax.evaluation.hierarchical import game_keys, make_evaluate

    models, _, _, task_starts, tables = small
    tasks = as_task(jax.tree.map(lambda x: jnp.concatenate([x, x, x]), task_starts))
    n = int(tasks.goal.shape[0])
    proposals = jnp.zeros((n, 3, world.n_items), jnp.int32)
    proposals = proposals.at[jnp.arange(n), :, tasks.goal].set(1)
    run = jax.jit(make_evaluate(world, policies.fixed_sequence_manager(models, tables),
                                random_employee(world, tables, models.length), 3, 4))  # fmt: skip
    key = jax.random.key(3)
    whole = run(key, tasks, proposals)
    pick = np.array([0, n - 1])
    part = lambda x: x[pick]  # noqa: E731
    kept = run(jax.random.split(key, n)[pick], jax.tree.map(part, tasks), proposals[pick])
    for name in ("employee_tokens", "steps", "invalid", "success"):
        expected = np.asarray(getattr(whole, name))[pick]
        np.testing.assert_array_equal(np.asarray(getattr(kept, name)), expected, err_msg=name)
    other = run(key, jax.tree.map(part, tasks), proposals[pick])
    assert not np.array_equal(np.asarray(other.employee_tokens),
                              np.asarray(whole.employee_tokens)[pick])  # fmt: skip
    with pytest.raises(ValueError, match="2 per-game keys for a batch of 3 games"):
        game_keys(jax.random.split(key, 2), 3)


def test_a_manager_episode_begins_with_the_start_inventory(small, world):
    models, agent, _, task_starts, tables = small
    config = cem.manager_cem(subgoal_budget=1, max_steps=1, exploration=0.0)
    one = jax.tree.map(lambda x: x[0], task_starts)
    given = jnp.zeros(world.n_items, jnp.int32).at[jnp.array([3, 7])].set(jnp.array([2, 5]))
    before = given.at[7].set(0)
    run = jax.jit(lambda s: cem.manager_episode(models, world, tables, config, agent,
                                                jax.random.key(0), s))  # fmt: skip
    empty = run(one)
    from_state = run(one.replace(counts=given, prev_counts=before))
    assert (np.asarray(empty.view.counts[0]) == 0).all()
    assert (np.asarray(from_state.view.counts[0]) == np.asarray(given)).all()
    assert (np.asarray(from_state.view.prev_counts[0]) == np.asarray(before)).all()


def test_generated_manager_starts_are_fresh_draws_without_the_excluded_instances(world):
    """`starts.generated_tasks` (`ManagerCEMBudget.starts="generated"`, not the paper's):
    the generator's own draws in order, from the empty inventory, the same for the same
    seed, and an excluded instance (goal and command *set*, in any order) never among them."""
    from scope_jax.env.tasks import sample_task
    from scope_jax.evaluation.reports import instance_keys as keys_of
    from scope_jax.pipeline.starts import generated_tasks

    def instance_keys(goal, commands):
        return keys_of(goal, commands, world.max_commands)

    plain = generated_tasks(world, 40, 3)
    draws = jax.vmap(lambda k: sample_task(k, world))(
        jax.random.split(jax.random.fold_in(jax.random.key(3), 0), 256)
    )
    np.testing.assert_array_equal(np.asarray(plain.goal), np.asarray(draws.goal)[:40])
    np.testing.assert_array_equal(np.asarray(plain.commands), np.asarray(draws.commands)[:40])
    assert plain.counts is None and plain.prev_counts is None  # the empty inventory
    again = generated_tasks(world, 40, 3)
    np.testing.assert_array_equal(np.asarray(again.commands), np.asarray(plain.commands))
    assert not np.array_equal(np.asarray(generated_tasks(world, 40, 4).commands),
                              np.asarray(plain.commands))  # fmt: skip

    # Exclude draws 0, 2 and 5, given with their commands in reverse order in a narrower
    # table (an instance is its goal and command set, whatever the order and width).
    pick = np.array([0, 2, 5])
    rows = [row[row >= 0][::-1] for row in np.asarray(plain.commands)[pick]]
    width = max(r.size for r in rows) + 1
    reordered = np.stack([np.pad(r, (0, width - r.size), constant_values=-1) for r in rows])
    assert width < plain.commands.shape[1]
    excluded = cem.TaskStarts(goal=plain.goal[pick], commands=jnp.asarray(reordered))
    fresh = generated_tasks(world, 40, 3, [excluded])
    keys_plain = instance_keys(draws.goal, draws.commands)
    banned = set(instance_keys(excluded.goal, excluded.commands))
    expected = [k for k in keys_plain if k not in banned][:40]
    assert instance_keys(fresh.goal, fresh.commands) == expected
    assert len(expected) == 40 and sum(k in banned for k in keys_plain[:40]) >= 3

    def sets(goal, commands):  # the instances, computed here, not by `instance_keys`
        return {(int(g), frozenset(int(c) for c in row if c >= 0))
                for g, row in zip(np.asarray(goal), np.asarray(commands), strict=True)}  # fmt: skip

    assert not sets(fresh.goal, fresh.commands) & sets(plain.goal[pick], plain.commands[pick])
    with pytest.raises(ValueError, match="n >= 1"):
        generated_tasks(world, 0, 3)


def test_the_rollouts_manager_decodes_greedily_only_when_asked(small, world):
    models, agent, _, task_starts, tables = small

    def first_proposals(greedy, seeds):
        """The first proposals of both starts under each seed's key (one compiled program)."""
        config = cem.manager_cem(n_rollouts=2, subgoal_budget=1, max_steps=1, exploration=0.0,
                                 greedy_rollout_manager=greedy)  # fmt: skip
        _, iteration = cem.make_iteration(models, world, tables, config, "manager")
        collect = jax.jit(jax.vmap(lambda k: iteration.collect(agent, k, task_starts)[2](
            jnp.ones((2, 1), jnp.float32)).tokens))  # fmt: skip
        return list(np.asarray(collect(jax.vmap(jax.random.key)(jnp.array(seeds)))))

    view = rollout.AgentView(counts=jnp.zeros((2, world.n_items), jnp.int32),
                             prev_counts=jnp.zeros((2, world.n_items), jnp.int32),
                             target=jnp.zeros((2, world.n_items), jnp.int32),
                             goal=task_starts.goal, commands=task_starts.commands)  # fmt: skip
    inputs = jax.vmap(lambda v: policies.manager_inputs(models, agent, tables, v))(view)
    greedy = np.asarray(models.manager.greedy(agent.manager, inputs))
    # Greedy: every key gives the greedy policy's proposal (what the evaluation makes).
    for proposals in first_proposals(True, [0, 1, 2]):
        np.testing.assert_array_equal(proposals, greedy)
    # The default samples: the keys give other texts (random weights, a 583-token vocabulary).
    sampled = first_proposals(False, [0, 1, 2])
    assert any((s != greedy).any() for s in sampled)
    assert (sampled[0] != sampled[1]).any()


def test_manager_cem_tuples_are_what_the_greedy_manager_saw_and_said(small, world):
    """CEM learns (s, g̃) as the rollout made it: the greedy rollout manager, decoding
    again from each learnt tuple's inputs (goal, s_{t-1}, s_t, commands as the learning
    step reads them), says the tuple's tokens. Starts from given inventories, so that s_t
    and s_{t-1} differ and the rows' views differ (a tuple built from the wrong view gives
    other tokens: checked by swapping s_t and s_{t-1})."""
    models, agent, _, task_starts, tables = small
    n = task_starts.goal.shape[0]
    counts = jnp.zeros((n, world.n_items), jnp.int32).at[:, jnp.array([3, 9, 40])].set(
        jnp.array([[2, 1, 0], [0, 4, 7]]))  # fmt: skip
    starts = task_starts.replace(counts=counts, prev_counts=counts.at[:, 9].set(0))
    config = cem.manager_cem(n_rollouts=n, subgoal_budget=3, max_steps=1, exploration=0.0,
                             greedy_rollout_manager=True)  # fmt: skip
    _, iteration = cem.make_iteration(models, world, tables, config, "manager")

    @jax.jit
    def learnt_tuples(key):
        _, learnt, tuples, _ = iteration.collect(agent, key, starts)
        return tuples(learnt.astype(jnp.float32))

    t = learnt_tuples(jax.random.key(0))
    rows = np.asarray(t.weight) > 0
    assert rows.sum() >= n
    decode = jax.jit(models.manager.greedy)
    said = np.asarray(decode(agent.manager, t.inputs(agent.command_latents)))
    np.testing.assert_array_equal(said[rows], np.asarray(t.tokens)[rows])
    assert len({tuple(r) for r in said[rows]}) > 1  # the views differ, and so do the texts
    swapped = t.replace(state=t.state_prev, state_prev=t.state)
    other = np.asarray(decode(agent.manager, swapped.inputs(agent.command_latents)))
    assert (other[rows] != np.asarray(t.tokens)[rows]).any()


def test_a_success_the_greedy_baseline_also_reaches_teaches_nothing_under_selection():
    learnt = jnp.array([[1, 1, 0], [1, 1, 1], [1, 0, 0], [1, 1, 0]], bool)
    success = jnp.array([True, True, False, False])
    baseline = jnp.array([True, False, True, False])
    kept = np.asarray(cem.improvements(learnt, success, baseline))
    np.testing.assert_array_equal(kept[0], [0, 0, 0])  # both reach it: nothing new
    np.testing.assert_array_equal(kept[1], [1, 1, 1])  # the greedy fails: an improvement
    np.testing.assert_array_equal(kept[2:], np.asarray(learnt[2:]))  # failures untouched
    weights = cem.learning_weights(jnp.asarray(kept), success, jnp.zeros(4, bool), 1.0)
    np.testing.assert_allclose(np.asarray(weights)[1], [1 / 3] * 3)
    assert float(jnp.sum(weights[0])) == 0.0


def test_the_selection_baseline_is_the_greedy_manager_without_exploration(small, world):
    models, agent, _, task_starts, tables = small
    sizes = dict(n_rollouts=2, subgoal_budget=1, max_steps=1)

    def collected(**options):
        config = cem.manager_cem(**sizes, **options)
        _, iteration = cem.make_iteration(models, world, tables, config, "manager")

        def run(k):
            success, learnt, _, metrics = iteration.collect(agent, k, task_starts)
            return success, learnt, metrics

        return jax.jit(run)(jax.random.key(3))

    greedy_success, _, _ = collected(greedy_rollout_manager=True, exploration=0.0)
    success, _, metrics = collected(select_over_greedy=True, exploration=0.5)
    plain_success, _, plain = collected(exploration=0.5)
    assert float(metrics["greedy_success"]) == float(jnp.mean(greedy_success))
    assert float(metrics["improvements"]) <= float(jnp.mean(success))
    # The rollouts themselves are the paper's (the baseline is an extra episode).
    np.testing.assert_array_equal(np.asarray(success), np.asarray(plain_success))
    assert "greedy_success" not in plain
    with pytest.raises(ValueError, match="select_over_greedy"):
        cem.make_iteration(models, world, tables, cem.CEMConfig(select_over_greedy=True),
                           "employee")  # fmt: skip


# -- 4. The kept-failure weight --------------------------------------------------------


def test_kept_failures_weigh_what_the_config_says():
    active = jnp.array([[1, 1, 0, 0], [1, 1, 1, 1], [1, 0, 0, 0]], bool)
    success = jnp.array([True, False, False])
    kept = jnp.array([False, True, False])
    w = np.asarray(cem.learning_weights(active, success, kept, 0.25))
    np.testing.assert_allclose(w[0], [0.5, 0.5, 0, 0])
    np.testing.assert_allclose(w[1], [0.0625] * 4)  # 0.25 x 1/4
    np.testing.assert_allclose(w[2], 0)
    # 1.0: a kept failure weighs as a success (the default, as before the option).
    same = cem.learning_weights(active, success, kept, 1.0)
    np.testing.assert_array_equal(same, cem.trajectory_weights(active, success | kept))
    with pytest.raises(ValueError, match="kept_failure_weight"):
        cem.CEMConfig(kept_failure_weight=-1.0)


def _one_text_tuples(models):
    """A tuples builder for `iteration.learn`: one tuple per step, each the same text (first
    token 5), weighted as the learning step says."""
    d, m, length = models.employee.config.latent_dim, models.max_commands, models.length

    def tuples_fn(weights):
        flat = weights.reshape(-1)
        t = cem.empty_tuples(flat.shape[0], d, m, length)
        return t.replace(weight=flat, tokens=t.tokens.at[:, 0].set(5))

    return tuples_fn


def test_the_learning_step_buffers_kept_failures_at_their_weight(small, world):
    models, agent, _, _, tables = small
    config = cem.CEMConfig(n_rollouts=2, max_steps=2, updates_per_rollout=1, batch_size=2,
                           buffer_size=8, keep_failed=1.0, kept_failure_weight=0.5)  # fmt: skip
    init, iteration = cem.make_iteration(models, world, tables, config, "employee")
    tuples_fn = _one_text_tuples(models)

    success = jnp.array([True, False])
    active = jnp.ones((2, 2), bool)
    state, _ = iteration.learn(init(agent.employee), agent, jax.random.key(0), success, active,
                               tuples_fn)  # fmt: skip
    assert sorted(np.asarray(state.buffer.weight[: int(state.filled)]).tolist()) == \
        [0.25, 0.25, 0.5, 0.5]  # fmt: skip


def test_the_learning_step_reports_its_gradient_and_step_sizes(small, world):
    models, agent, _, _, tables = small
    config = cem.CEMConfig(n_rollouts=2, max_steps=2, updates_per_rollout=2, batch_size=2,
                           buffer_size=8, keep_failed=0.0, learning_rate=1e-3)  # fmt: skip
    init, iteration = cem.make_iteration(models, world, tables, config, "employee")
    tuples_fn = _one_text_tuples(models)

    active = jnp.ones((2, 2), bool)
    learn = jax.jit(lambda s: iteration.learn(init(agent.employee), agent, jax.random.key(0), s,
                                              active, tuples_fn)[1])  # fmt: skip
    taught = learn(jnp.array([True, False]))
    trained = sum(x.size for x in jax.tree.leaves(agent.employee))
    assert int(taught["updates"]) == 2 and float(taught["grad_norm"]) > 0
    # Adam moves each parameter by at most about the rate, whatever the gradient's size.
    assert 0 < float(taught["update_norm"]) <= 1e-3 * np.sqrt(trained) * 1.01
    # Nothing to learn: no update, and both sizes 0.
    idle = learn(jnp.array([False, False]))
    assert int(idle["updates"]) == 0
    assert float(idle["grad_norm"]) == 0.0 and float(idle["update_norm"]) == 0.0


def test_without_learn_invalid_steps_a_success_teaches_only_its_valid_steps():
    # Two successes of three steps; the first's opening action failed (and so did its
    # retry), the second's steps were all valid; a failure is never taught.
    traces = _trace(active=[[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 0, 0]],
                    valid=[[0, 1, 1, 0], [1, 1, 1, 0], [0, 0, 0, 0]])  # fmt: skip
    success, kept = jnp.array([True, True, False]), jnp.zeros(3, bool)
    weights = {
        learn: np.asarray(cem.learning_weights(
            jnp.asarray(cem.learnt_steps(traces.active, traces.valid, learn), bool), success,
            kept, 1.0))
        for learn in (True, False)
    }  # fmt: skip
    third = 1 / 3
    np.testing.assert_allclose(weights[True][0], [third, third, third, 0])  # the default
    np.testing.assert_allclose(weights[False][0], [0, 0.5, 0.5, 0])  # 1/|valid steps|
    np.testing.assert_allclose(weights[False][1], weights[True][1])
    np.testing.assert_allclose(weights[False][2], 0)


def test_without_learn_unreached_subgoals_a_manager_success_teaches_its_reached_ones():
    # A manager success of three proposals whose first was not reached (the employee
    # failed on it): only the two reached proposals are taught, at 1/2 each.
    active = jnp.array([[1, 1, 1, 0]], bool)
    reached = jnp.array([[0, 1, 1, 0]], bool)
    success, kept = jnp.array([True]), jnp.zeros(1, bool)
    for learn, expected in ((True, [1 / 3] * 3 + [0]), (False, [0, 0.5, 0.5, 0])):
        mask = cem.learnt_steps(active, reached, learn)
        np.testing.assert_allclose(cem.learning_weights(mask, success, kept, 1.0)[0], expected)


def test_the_true_env_world_model_applies_what_the_ewm_rejects(small, world, stick):
    models, agent, _, _, tables = small
    task, ids, get_log, _ = stick
    state = core.reset(world, task.replace(commands=task.commands[:16]))

    def step(world_model, gate=True, action=get_log):
        config = cem.CEMConfig(ewm_threshold=1e9, world_model=world_model,  # rejects all
                               ewm_gate=gate, ewm_valid_if_applied=True)  # fmt: skip
        transition = cem.world_transition(models, agent, world, tables, config)
        tokens = render_action(tables, action, models.length)
        return jax.jit(transition)(jax.random.key(0), state, state, action, tokens)

    new, valid = step("learned")
    assert not bool(valid) and int(new.counts[ids["oak_logs"]]) == 0
    new, valid = step("true_env")
    assert bool(valid) and int(new.counts[ids["oak_logs"]]) == 1
    # The gate off: the network's verdict is ignored and the strict rules decide, so the
    # get is applied and a craft without its ingredients is still invalid.
    new, valid = step("learned", gate=False)
    assert bool(valid) and int(new.counts[ids["oak_logs"]]) == 1
    _, valid = step("learned", gate=False, action=stick[3])  # planks from no logs
    assert not bool(valid)
    with pytest.raises(ValueError, match="world_model"):
        cem.CEMConfig(world_model="dreams")


def test_the_greedy_manager_episode_in_the_true_env_is_the_evaluation(small, world, stick,
                                                                     monkeypatch):  # fmt: skip
    """The manager CEM's greedy episode under `world_model="true_env"` (the headroom and
    drift probes' true-env figure) plays exactly the evaluation's game: same proposals,
    same employee steps, same final inventory. In particular the MWM's revert of unreached
    subgoals belongs to the MWM, not to the true env. Scripted policies stand in for the
    networks on both sides (a manager asking for a stick, an employee getting logs), so the
    unreached subgoals leave logs a revert would take away."""
    from scope_jax.evaluation.hierarchical import make_evaluate

    models, agent, _, _, tables = small
    task, ids, get_log, _ = stick
    stick_goal = jnp.zeros(world.n_items, jnp.int32).at[ids["stick"]].set(1)
    manager, employee = _manager(world, stick_goal), _scripted(tables, get_log)
    monkeypatch.setattr(policies, "manager_fn", lambda *args, **kwargs: manager)
    monkeypatch.setattr(policies, "employee_fn", lambda *args, **kwargs: employee)
    starts = cem.TaskStarts(goal=task.goal[None], commands=task.commands[None])
    key = jax.random.key(5)
    config = cem.manager_cem(subgoal_budget=2, max_steps=3, exploration=0.3,
                             revert_unreached=True, world_model="true_env")  # fmt: skip

    def episode(config):
        return jax.jit(lambda k: cem.greedy_manager_episodes(
            models, world, tables, config, agent, k, starts))(jax.random.split(key, 1))  # fmt: skip

    ours = episode(config)
    theirs = make_evaluate(world, manager, employee, budget=2, employee_steps=3)(
        key, jax.tree.map(lambda x: x[None], task))  # fmt: skip
    for name in ("tokens", "ok", "reached", "active", "success", "steps", "invalid",
                 "employee_tokens", "employee_valid", "employee_active"):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(getattr(ours, name)),
                                      np.asarray(getattr(theirs, name)), err_msg=name)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(ours.final_state.counts),
                                  np.asarray(theirs.final_state.counts))  # fmt: skip
    assert not np.asarray(theirs.reached).any()
    assert int(theirs.final_state.counts[0, ids["oak_logs"]]) == 6  # kept, as the world does
    # The same config in the MWM (the learned world, its network gate off) reverts.
    mwm = episode(dataclasses.replace(config, world_model="learned", ewm_gate=False))
    assert (np.asarray(mwm.final_state.counts) == 0).all()
    assert int(mwm.steps[0]) == int(theirs.steps[0]) == 6


# -- 5. The CEM objective --------------------------------------------------------------


def test_the_cem_loss_option_is_the_imitation_loss_on_the_same_batch(small, world):
    models, agent, starts, _, tables = small
    assert models.employee.config.latent_match_weight > 0  # the term that tells them apart
    n = 4
    encode = jax.vmap(lambda c: policies.encode_counts(models, agent, tables, c))
    counts = jnp.zeros((n, starts.counts.shape[1]), jnp.int32).at[jnp.arange(n), 0].set(1)
    rows = cem.Tuples(goal=encode(counts), state_prev=encode(counts * 0), state=encode(counts),
                      commands=cem._command_ids(models, jnp.repeat(starts.commands[:1], n, 0)),
                      tokens=jnp.tile(jnp.arange(5, 5 + models.length), (n, 1)).at[:, 6:].set(0),
                      weight=jnp.ones(n))  # fmt: skip
    inputs = rows.inputs(agent.command_latents)
    row_weight = jnp.array([1.0, 1.0, 0.0, 1.0])
    key = jax.random.key(3)
    params = agent.employee

    def cem_loss(imitation):
        config = cem.CEMConfig(imitation_loss=imitation)
        _, iteration = cem.make_iteration(models, world, tables, config, "employee")
        return float(jax.jit(iteration.loss)(params, agent, inputs, rows.tokens, row_weight,
                                             key))  # fmt: skip

    # The imitation stage's own train step on the batch it would build: the same rows,
    # the target latent the autoencoder's latent of the target text.
    training = policy_training(models.employee.config)
    batch = {f: getattr(inputs, f) for f in ("commands", "command_mask", "goal", "state_prev",
                                             "state")}  # fmt: skip
    batch |= {"tokens": rows.tokens, "weight": row_weight,
              "target_latent": policies.encode_tokens(models, agent, rows.tokens)}  # fmt: skip
    _, metrics = training.train_step(training.state_from_params(params), batch, key)
    np.testing.assert_allclose(cem_loss(True), float(metrics["loss"]), rtol=1e-5)
    np.testing.assert_allclose(cem_loss(False), float(metrics["nll"]), rtol=1e-5)
    assert abs(cem_loss(True) - cem_loss(False)) > 1e-3


# -- Imitation tuples in the CEM batch (a measured regulariser, off in the presets) -----


def _rows(models, starts, n, first_token, weight):
    """n tuples of the small setup's first task, their target tokens starting at
    `first_token` (so that two sets teach different texts)."""
    d, length = models.employee.config.latent_dim, models.employee.config.max_len
    text = jnp.zeros(length, jnp.int32).at[:6].set(first_token + jnp.arange(6))
    return cem.Tuples(goal=jnp.full((n, d), 0.1), state_prev=jnp.zeros((n, d)),
                      state=jnp.full((n, d), -0.1),
                      commands=cem._command_ids(models, jnp.repeat(starts.commands[:1], n, 0)),
                      tokens=jnp.tile(text, (n, 1)), weight=jnp.full((n,), weight))  # fmt: skip


def _learner(small, world, share):
    """(own_token, demos, any_success) -> the employee's parameters after one CEM learning
    step whose rollouts taught tuples of `own_token` texts (every rollout a success, or
    none), compiled once per share."""
    models, agent, starts, _, tables = small
    config = cem.CEMConfig(n_rollouts=4, max_steps=2, updates_per_rollout=2, batch_size=4,
                           keep_failed=0.0, demonstration_share=share)  # fmt: skip
    init, iteration = cem.make_iteration(models, world, tables, config, "employee")
    active = jnp.ones((4, 2), bool)

    @jax.jit
    def learn(own_token, demos, any_success):
        def tuples_fn(weights):
            own = _rows(models, starts, 8, own_token, 1.0)
            return own.replace(weight=weights.reshape(-1))

        success = jnp.full(4, any_success)
        state, _ = iteration.learn(init(agent.employee), agent, jax.random.key(0), success,
                                   active, tuples_fn, demos)  # fmt: skip
        return state.params

    return lambda own_token, demos, any_success=True: jax.tree_util.tree_leaves(
        learn(own_token, demos, any_success)
    )


def _same(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b, strict=True))


def test_demonstration_share_decides_which_tuples_the_cem_step_learns(small, world):
    models, _, starts, _, _ = small
    demos_a, demos_b = _rows(models, starts, 6, 20, 1.0), _rows(models, starts, 6, 40, 1.0)
    # 0 (the default, the paper's CEM): the imitation tuples are not read at all.
    off = _learner(small, world, 0.0)
    none = off(5, None)
    assert _same(none, off(5, demos_a)) and _same(none, off(5, demos_b))
    assert not _same(none, off(9, None))  # the rollouts' texts count
    # 1: only the imitation tuples are learnt; what the rollouts taught does not matter,
    # and a step whose rollouts all failed still learns from them.
    full = _learner(small, world, 1.0)
    only = full(5, demos_a)
    assert _same(only, full(9, demos_a)) and _same(only, full(5, demos_a, False))
    assert not _same(only, full(5, demos_b))
    # A half: both sources move the step.
    half_of = _learner(small, world, 0.5)
    half = half_of(5, demos_a)
    assert not _same(half, half_of(9, demos_a)) and not _same(half, half_of(5, demos_b))
    with pytest.raises(ValueError, match="demonstration_share = 0.5 needs the imitation"):
        half_of(5, None)
    with pytest.raises(ValueError, match="demonstration_share"):
        cem.CEMConfig(demonstration_share=1.5)


def test_imitation_tuples_are_the_imitation_rows():
    from scope_jax.pipeline.batches import Commands, Gather
    from scope_jax.pipeline.cem_loop import imitation_tuples

    table = np.arange(12, dtype=np.float32).reshape(4, 3)  # 4 texts, latent width 3
    command_table = -np.arange(15, dtype=np.float32).reshape(5, 3)
    ids = np.array([[2, 0, -1], [4, -1, -1]])
    data = {"goal": Gather(table, np.array([1, 3])), "state_prev": Gather(table, np.array([0, -1])),
            "state": Gather(table, np.array([2, 2])), "tokens": np.array([[5, 6, 0], [7, 0, 0]]),
            "commands": Commands(command_table, ids, 4),
            "command_mask": Commands(command_table, ids, 4, mask=True)}  # fmt: skip
    t = imitation_tuples(data, 4)
    np.testing.assert_array_equal(t.goal, table[[1, 3]])
    np.testing.assert_array_equal(t.state_prev, [table[0], np.zeros(3)])  # id -1: zeros
    np.testing.assert_array_equal(t.state, table[[2, 2]])
    np.testing.assert_array_equal(t.commands, [[2, 0, -1, -1], [4, -1, -1, -1]])
    np.testing.assert_array_equal(t.tokens, data["tokens"])
    np.testing.assert_array_equal(t.weight, [1.0, 1.0])
    # Read through the policy's command table, they are the rows imitation trained on.
    inputs = t.inputs(jnp.asarray(command_table))
    np.testing.assert_array_equal(inputs.commands[:, :3], data["commands"][np.arange(2)])


# -- Recovery starts for the employee's CEM (an option, off in the presets) -------------


def _counts(world, held=None):
    """A count vector: {item index: count}."""
    out = jnp.zeros(world.n_items, jnp.int32)
    for index, n in (held or {}).items():
        out = out.at[index].set(n)
    return out


def test_the_demonstration_oracle_names_the_row_after_the_last_satisfied_one(world, tokenizer,
                                                                             stick):  # fmt: skip
    """Logs, then planks, then the goal: an employee that only gets logs reaches the first,
    then misses the planks from one log and again from four (the oracle re-names them: the
    log row stays satisfied); those two misses, and only they, are the recovery starts."""
    from scope_jax.pipeline.starts import missed_proposals

    task, ids, get_log, _ = stick
    log, planks = ids["oak_logs"], ids["oak_planks"]
    true = jnp.stack([_counts(world, {log: 1}), _counts(world, {planks: 4})])
    seen = true.at[1].set(_counts(world, {ids["stick"]: 4}))  # a remapped name
    models = types.SimpleNamespace(length=30)  # all the oracle reads of the models
    manager = policies.demonstration_manager(models, tokenizer.tables, seen, true, 2, task.goal)
    trace = jax.jit(lambda k: rollout.manager_rollout(
        k, manager, _scripted(tokenizer.tables, get_log), rollout.env_transition(world),
        core.reset(world, task), budget=3, employee_steps=3))(jax.random.key(0))  # fmt: skip
    assert np.asarray(trace.reached).tolist() == [True, False, False]
    assert (np.asarray(trace.true) == np.asarray(true)[[0, 1, 1]]).all()
    assert (np.asarray(trace.seen) == np.asarray(seen)[[0, 1, 1]]).all()
    starts = missed_proposals(jax.tree.map(lambda x: x[None], trace))
    assert np.asarray(starts.counts)[:, ids["oak_logs"]].tolist() == [1, 4]
    assert (np.asarray(starts.true) == np.asarray(true)[1]).all()
    assert (np.asarray(starts.seen) == np.asarray(seen)[1]).all()
    assert (np.asarray(starts.goal) == int(task.goal)).all()
    # After the last row the oracle names the goal itself.
    one_row = policies.demonstration_manager(models, tokenizer.tables, seen[:1], true[:1], 1,
                                             task.goal)  # fmt: skip
    view = rollout.AgentView(counts=_counts(world, {log: 1}), prev_counts=_counts(world),
                             target=_counts(world), goal=task.goal,
                             commands=task.commands)  # fmt: skip
    _, shown, checked, ok = one_row(jax.random.key(0), view)
    goal_row = np.asarray(_counts(world, {int(task.goal): 1}))
    assert bool(ok) and (np.asarray(shown) == goal_row).all()
    assert (np.asarray(checked) == goal_row).all()


def test_recovery_rows_make_up_the_share_of_the_start_table(world):
    from scope_jax.pipeline.starts import with_recovery

    def table(n, first):
        rows = jnp.arange(first, first + n, dtype=jnp.int32)
        wide = jnp.repeat(rows[:, None], world.n_items, 1)
        return cem.Starts(prev_counts=wide, counts=wide, seen=wide, true=wide, goal=rows,
                          commands=jnp.repeat(rows[:, None], 4, 1))  # fmt: skip

    phi0, recovery = table(6, 0), table(2, 100)
    assert with_recovery(phi0, recovery, 0.0, 0) is phi0
    assert with_recovery(phi0, table(0, 100), 0.5, 0) is phi0
    quarter = with_recovery(phi0, recovery, 0.25, 0)  # 6 : 2
    assert np.asarray(quarter.goal)[:6].tolist() == list(range(6))
    assert sorted(np.asarray(quarter.goal)[6:].tolist()) == [100, 101]
    half = np.asarray(with_recovery(phi0, recovery, 0.5, 0).goal)  # 6 : 6, each row 3 times
    assert sorted(half[6:].tolist()) == [100] * 3 + [101] * 3
    rows = np.asarray(with_recovery(phi0, recovery, 0.5, 0).counts)
    assert (rows[:, 0] == np.concatenate([np.arange(6), half[6:]])).all()  # rows stay whole
    with pytest.raises(ValueError, match="recovery share"):
        with_recovery(phi0, recovery, 1.0, 0)


# -- 6. The EWM's acceptance -----------------------------------------------------------


def test_the_ewm_threshold_and_applied_validity(small, world, book, stick):
    models, agent, _, _, tables = small
    task, ids, get_log, craft_planks = stick
    task = task.replace(commands=task.commands[:16])
    state = core.reset(world, task)  # empty: the craft is inapplicable, the get applicable
    craft_tokens = render_action(tables, craft_planks, models.length)
    get_tokens = render_action(tables, get_log, models.length)

    def step(action, tokens, **options):
        transition = policies.ewm_transition(models, agent, world, tables, **options)
        return jax.jit(transition)(jax.random.key(0), state, state, action, tokens)

    # Accept everything: the inapplicable craft is "valid" but changes nothing (default)
    # or is reported invalid (valid = accepted and applied), so a retry would follow.
    new, valid = step(craft_planks, craft_tokens, threshold=-1e9)
    assert bool(valid) and (np.asarray(new.counts) == np.asarray(state.counts)).all()
    _, valid = step(craft_planks, craft_tokens, threshold=-1e9, valid_if_applied=True)
    assert not bool(valid)
    new, valid = step(get_log, get_tokens, threshold=-1e9, valid_if_applied=True)
    assert bool(valid) and int(new.counts[ids["oak_logs"]]) == 1
    # Reject everything: the applicable get is refused and not applied.
    new, valid = step(get_log, get_tokens, threshold=1e9)
    assert not bool(valid) and int(new.counts[ids["oak_logs"]]) == 0


def test_calibrated_threshold_maximises_accuracy_within_the_false_reject_budget():
    logits = np.array([-3.0, -2.0, -1.0, 0.5, 1.0, 2.0, 3.0, 4.0])
    valid = np.array([False, False, True, False, True, True, True, True])
    # Best accuracy rejects the two lowest (threshold between -2 and -1): 7/8, no valid lost.
    assert calibrate_threshold(logits, valid, 0.02) == -1.5
    # Rejecting the valid -1.0 too (threshold 0.75) is also 7/8 and costs 1/6 of the valid
    # ones; with a large budget the tie goes to the lower threshold, still -1.5.
    assert calibrate_threshold(logits, valid, 0.5) == -1.5
    # Invalid ones hidden among the lowest valid: accept all is the only allowed choice.
    valid2 = np.array([True, False, False, False, False, True, True, True])
    assert calibrate_threshold(logits, valid2, 0.0) == -4.0
    # A budget of 1/4 of the valid ones: reject the valid -3 with all four invalid, 7/8.
    assert calibrate_threshold(logits, valid2, 0.25) == 1.5
    with pytest.raises(ValueError, match="logits"):
        calibrate_threshold(logits, valid[:3])


def test_the_ewm_loss_weights_invalid_examples_by_its_class_weight():
    config = EWMConfig(latent_dim=8, d_model=16, n_layers=1, n_heads=2, ff_dim=32,
                       max_commands=3)  # fmt: skip
    k = jax.random.split(jax.random.key(0), 4)
    inputs = EWMInputs(commands=jax.random.normal(k[0], (6, 3, 8)),
                       command_mask=jnp.ones((6, 3), bool),
                       state_prev=jax.random.normal(k[1], (6, 8)),
                       state=jax.random.normal(k[2], (6, 8)),
                       action=jax.random.normal(k[3], (6, 8)))  # fmt: skip
    valid = jnp.array([True, True, True, True, False, False])
    plain = EWM(config)
    params = plain.init(jax.random.key(1))
    weighted = EWM(dataclasses.replace(config, invalid_weight=2.0))
    bce = optax.sigmoid_binary_cross_entropy(plain.logit(params, inputs),
                                             valid.astype(jnp.float32))  # fmt: skip
    np.testing.assert_allclose(float(plain.loss(params, inputs, valid)[0]), float(bce.mean()),
                               rtol=1e-6)  # fmt: skip
    expected = (bce[:4].sum() + 2.0 * bce[4:].sum()) / 6
    np.testing.assert_allclose(float(weighted.loss(params, inputs, valid)[0]), float(expected),
                               rtol=1e-6)  # fmt: skip


# -- 8. The contracts ------------------------------------------------------------------


def test_the_rollouts_contracts_are_explicit(small):
    models, agent, _, _, tables = small
    plain = lambda key, view: None  # noqa: E731
    assert rollout.as_employee(plain).act is plain and not rollout.as_employee(plain).cached
    assert rollout.as_transition(plain).step_encoded is None
    with pytest.raises(TypeError, match="employee"):
        rollout.as_employee(3)
    with pytest.raises(ValueError, match="act_encoded"):
        rollout.Employee(plain, encode=plain)
    greedy = policies.employee_fn(models, agent, tables, greedy=True)
    assert greedy.cached and greedy.deterministic
    assert greedy.sampler.cached and not greedy.sampler.deterministic
    manager = policies.manager_fn(models, agent, tables, greedy=True)
    assert manager.deterministic and not manager.sampler.deterministic
    assert policies.ewm_transition(models, agent, None, tables).step_encoded is not None


# -- 7. Evaluation reports -------------------------------------------------------------


def _trace(**fields):
    """A hand-made batched ManagerTrace stand-in: only the fields the reports read."""

    return types.SimpleNamespace(**{k: np.asarray(v) for k, v in fields.items()})


def test_invalid_rates_per_attempt_and_per_decision():
    # Game 0: 3 executed steps, the 2nd retried after a failed attempt and still invalid
    # (2 failures) -> 4 attempts, 2 invalid; game 1: 1 step, valid, no retry.
    trace = _trace(steps=[4, 1], invalid=[2, 0],
                   employee_active=[[[1, 1, 1]], [[1, 0, 0]]],
                   employee_valid=[[[1, 0, 1]], [[1, 0, 0]]])  # fmt: skip
    from scope_jax.evaluation.reports import invalid_rates

    out = invalid_rates(trace)
    assert out["attempts"] == 5 and out["invalid_attempts"] == 2
    assert out["invalid_per_attempt"] == 2 / 5
    assert out["decisions"] == 4 and out["invalid_decisions"] == 1
    assert out["invalid_per_decision"] == 1 / 4


def test_success_by_plan_length_buckets():
    from scope_jax.evaluation.reports import success_by_plan_length

    length = [3, 4, 5, 8, 9, 16, 17, 40, 2, -1]
    success = [1, 0, 1, 1, 0, 0, 1, 0, 1, 0]
    out = success_by_plan_length(success, length)
    assert out["3-4"] == {"games": 2, "success": 0.5}
    assert out["5-8"] == {"games": 2, "success": 1.0}
    assert out["9-16"] == {"games": 2, "success": 0.0}
    assert out["17+"] == {"games": 2, "success": 0.5}
    assert out["shorter"] == {"games": 1, "success": 1.0}
    assert out["no_plan"] == {"games": 1, "success": 0.0}
    assert success_by_plan_length([1], [3])["5-8"] == {"games": 0, "success": None}
    with pytest.raises(ValueError, match="plan_length"):
        success_by_plan_length([1, 0], [3])


def test_planner_steps_per_subgoal_counts_only_the_planners_actions_since_the_last_reached():
    """A subgoal spans the planner's actions from the last reached boundary to its own: the
    injected action is not counted, a subgoal held when the previous one is reached spans
    0, one never reached spans 0 and the next one starts from the last reached boundary."""
    from scope_jax.evaluation.reports import planner_steps_per_subgoal

    injected = np.zeros((2, 12), bool)
    injected[0, 1] = True  # demo 0: action 1 is a random one
    length = [6, 10]
    boundaries = [[3, 3, -1, 6], [10, -1, -1, -1]]
    exists = [[True] * 4, [True, False, False, False]]
    plan, segments = planner_steps_per_subgoal(injected, length, boundaries, exists)
    assert plan.tolist() == [5, 10]
    assert segments.tolist() == [[2, 0, 0, 3], [10, 0, 0, 0]]


def test_subgoal_fit_and_budget_use_by_plan_length():
    """The fit: a demo with more subgoals than the manager's proposals is over budget, one
    with a subgoal longer than an employee episode is too long. The use: a failed game that
    made and reached every allowed proposal spent the budget; one that stopped short or
    left a proposal unreached did not."""
    from scope_jax.evaluation.reports import budget_use, subgoal_fit

    fit = subgoal_fit([5, 10], [[2, 0, 0, 3], [10, 0, 0, 0]], [4, 1], rollout_steps=8,
                      subgoal_budget=3)  # fmt: skip
    assert fit["5-8"] == {"demos": 1, "subgoals": 4.0, "over_budget": 1.0, "too_long": 0.0,
                          "longest": 3.0}  # fmt: skip
    assert fit["9-16"] == {"demos": 1, "subgoals": 1.0, "over_budget": 0.0, "too_long": 1.0,
                           "longest": 10.0}  # fmt: skip
    assert fit["3-4"]["demos"] == 0 and fit["3-4"]["too_long"] is None
    use = budget_use(success=[1, 0, 0, 0], subgoals=[2, 10, 10, 4], reached=[2, 10, 3, 4],
                     plan_length=[3, 5, 6, 17], subgoal_budget=10)  # fmt: skip
    assert use["3-4"] == {"games": 1, "success": 1.0, "failed": 0, "budget_spent": None,
                          "reached": None}  # fmt: skip
    assert use["5-8"] == {"games": 2, "success": 0.0, "failed": 2, "budget_spent": 0.5,
                          "reached": 6.5}  # fmt: skip
    assert use["17+"]["budget_spent"] == 0.0 and use["17+"]["reached"] == 4.0


def test_lost_to_counts_the_games_only_the_other_agent_solves_by_plan_length():
    """Five games, plan lengths 3, 4, 9, 9, 20: the other agent solves games 0, 2, 3, 4 and
    this one games 1, 2; so it loses 0 (3-4 steps), 3 and 4 (9-16, 17+) and wins 1. Of its
    lost games, 0 and 3 used all 10 proposals and 3, 4 reached at most 2 of them."""
    from scope_jax.evaluation.reports import lost_to

    out = lost_to(success=[0, 1, 1, 0, 0], other_success=[1, 0, 1, 1, 1],
                  subgoals=[10, 3, 2, 10, 7], reached=[4, 3, 2, 1, 2],
                  plan_length=[3, 4, 9, 9, 20], subgoal_budget=10)  # fmt: skip
    assert out["3-4"] == {"games": 2, "lost": 1, "won": 1, "all_proposals": 1.0,
                          "stalled": 0.0}  # fmt: skip
    assert out["9-16"] == {"games": 2, "lost": 1, "won": 0, "all_proposals": 1.0,
                           "stalled": 1.0}  # fmt: skip
    assert out["17+"] == {"games": 1, "lost": 1, "won": 0, "all_proposals": 0.0,
                          "stalled": 1.0}  # fmt: skip
    assert out["5-8"] == {"games": 0, "lost": 0, "won": 0, "all_proposals": None,
                          "stalled": None}  # fmt: skip
    with pytest.raises(ValueError, match="5 games against 4"):
        lost_to([0] * 5, [0] * 4, [0] * 5, [0] * 5, [3] * 5, 10)


def test_proposal_kinds_sort_each_proposal_by_what_became_of_it():
    """Two games, three proposal slots, employee episodes of 8 steps. Game 0: proposal A
    missed though the planner holds it 3 steps away (the employee's miss), changing
    nothing; A again (a repeat of a miss), missed with the inventory changed; then B,
    reached. Game 1: an unparseable proposal; C held already; D missed, 12 planner steps
    away (beyond one episode) and not on the planner's way to the goal; and so the first
    miss of game 0 is within reach, of game 1 unparseable. Only game 0 selected: 3
    proposals, 2 missed within reach."""
    from scope_jax.evaluation.reports import PROPOSAL_KINDS, kind_shares, proposal_kinds

    a, b, c, d = [1, 2], [3, 4], [5, 6], [7, 8]
    tokens = np.array([[a, a, b], [[0, 0], c, d]])
    before = np.array([[[0, 0], [0, 0], [1, 0]], [[0, 0], [0, 0], [0, 0]]])
    after = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [0, 0], [0, 1]]])
    kinds = proposal_kinds(
        active=[[1, 1, 1], [1, 1, 1]], ok=[[1, 1, 1], [0, 1, 1]],
        reached=[[0, 0, 1], [0, 1, 0]], already_held=[[0, 0, 0], [0, 1, 0]],
        distance=[[3, 3, 1], [-1, 0, 12]], employee_steps=8, tokens=tokens,
        counts_before=before, counts_after=after, way=[[2, 2, 1], [-1, 0, -1]],
    )  # fmt: skip
    as_lists = {k: v.astype(int).tolist() for k, v in kinds.items()}
    assert as_lists == {
        "unparseable": [[0, 0, 0], [1, 0, 0]],
        "already_held": [[0, 0, 0], [0, 1, 0]],
        "reached": [[0, 0, 1], [0, 0, 0]],
        "missed_within_reach": [[1, 1, 0], [0, 0, 0]],
        "missed_beyond_reach": [[0, 0, 0], [0, 0, 1]],
        "missed_unmakeable": [[0, 0, 0], [0, 0, 0]],
        "repeats_a_miss": [[0, 1, 0], [0, 0, 0]],
        "changed_nothing": [[1, 0, 0], [0, 1, 0]],
        "off_the_way": [[0, 0, 0], [0, 0, 1]],
    }
    made = sum(kinds[k] for k in PROPOSAL_KINDS)
    assert made.max() == 1 and made.sum() == 6  # one kind each
    both = kind_shares(kinds, [1, 1])
    assert both["first_miss"] == {
        "unparseable": 1,
        "already_held": 0,
        "missed_within_reach": 1,
        "missed_beyond_reach": 0,
        "missed_unmakeable": 0,
        "none": 0,
    }
    one = kind_shares(kinds, [1, 0], distance=[[3, 3, 1], [-1, 0, 12]],
                      valid_steps=[[0, 2, 1], [0, 0, 0]])  # fmt: skip
    assert one["within_reach_distance"] == {3: 2} and one["within_reach_no_valid_action"] == 1
    assert one["games"] == 1 and one["proposals"] == 3
    assert one["missed_within_reach"] == 2 and one["missed_within_reach_share"] == 2 / 3
    assert one["first_miss"]["missed_within_reach"] == 1 and one["repeats_a_miss"] == 1


def test_goal_coverage_splits_by_goal_seen_in_train_and_counts_distinct_instances():
    """Games of a goal the train goals lack are "unseen"; an instance is the goal with its
    set of commands (slot order and padding ignored), and the instance-weighted success
    averages each instance's games first."""
    from scope_jax.evaluation.reports import goal_coverage, instance_keys

    goals = [1, 1, 1, 2, 3]
    commands = [[5, 6, -1], [6, 5, -1], [5, -1, 6], [7, -1, -1], [8, 9, -1]]
    assert len(set(instance_keys(goals, commands))) == 3
    out = goal_coverage([0, 0, 1, 1, 0], goals, commands, {2, 3})
    assert out["instances"] == 3 and out["most_games_of_one_instance"] == 3
    assert out["instance_weighted_success"] == (1 / 3 + 1 + 0) / 3
    assert out["unseen"] == {"games": 3, "instances": 1, "success": 1 / 3}
    assert out["seen"] == {"games": 2, "instances": 2, "success": 0.5}
    assert goal_coverage([1], [4], [[1, -1]], {4})["unseen"] == {
        "games": 0, "instances": 0, "success": None}  # fmt: skip
    with pytest.raises(ValueError, match="2 outcomes for 1 games"):
        goal_coverage([1, 0], [4], [[1, -1]], set())


def test_proposal_report_counts_unparseable_held_and_repeated():
    from scope_jax.evaluation.reports import proposal_flags, proposal_report

    a, b, c = [5, 6, 0], [7, 0, 0], [9, 9, 0]
    # Game 0: a, b, a (repeat), unparseable c, c again (unparseable, not a repeat), then
    # inactive a. Game 1: b already held, then b (repeat of a parsed one), a.
    trace = _trace(
        tokens=[[a, b, a, c, c, a], [b, b, a, a, a, a]],
        active=[[1, 1, 1, 1, 1, 0], [1, 1, 1, 0, 0, 0]],
        ok=[[1, 1, 1, 0, 0, 0], [1, 1, 1, 0, 0, 0]],
        already_held=[[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]],
    )
    flags = proposal_flags(trace)
    assert flags["repeated"].astype(int).tolist() == [[0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 0]]
    assert flags["unparseable"].sum() == 2 and flags["already_held"].sum() == 1
    out = proposal_report(trace)
    assert out["proposals"] == 8 and out["repeated"] == 2 and out["unparseable"] == 2
    assert out["already_held"] == 1 and out["repeated_share"] == 2 / 8


def test_plan_lengths_are_the_planners_and_minus_one_when_unsolved(world, stick):
    from scope_jax.evaluation.reports import plan_lengths

    task, *_ = stick
    batch = jax.tree.map(lambda x: x[None], task)
    # Counted by hand: get 1 oak log, craft 4 oak planks, craft 4 stick.
    assert plan_lengths(world, batch).tolist() == [3]
    assert plan_lengths(world, batch, max_steps=1).tolist() == [-1]


def test_demonstration_sequences_read_the_decomposition_asked_for():
    """The ceiling's oracle names the subgoals of the run's own decomposition: a hand run's
    whole inventories, not the llm rows, and the llm rows by default."""
    from scope_jax.data.types import SubgoalSet
    from scope_jax.pipeline.starts import demonstration_sequences

    def subgoal_set(name, n, items, counts):
        items, counts = np.asarray(items, np.int16), np.asarray(counts, np.int16)
        return SubgoalSet(name=name, completion="count", n=np.asarray(n, np.int16),
                          items=items, counts=counts,
                          boundaries=np.zeros(items.shape[0], np.int16))  # fmt: skip

    # Two trajectories: llm one item a subgoal; hand the whole inventory after each craft.
    llm = subgoal_set("llm", [1, 2], [[3], [3], [5]], [[4], [4], [1]])
    hand = subgoal_set("hand", [2, 1], [[3, -1], [3, 5], [2, 5]], [[4, 0], [2, 1], [1, 1]])
    split = types.SimpleNamespace(subgoals={"llm": llm, "hand": hand})
    true, seen, n = demonstration_sequences(split, np.array([1, 0]), 8, "hand")
    assert n.tolist() == [1, 2] and true.shape == (2, 2, 8) and (seen == true).all()
    assert {i: int(c) for i, c in enumerate(true[0, 0]) if c} == {2: 1, 5: 1}
    assert {i: int(c) for i, c in enumerate(true[1, 1]) if c} == {3: 2, 5: 1}
    assert not true[0, 1].any()  # padding past trajectory 1's one subgoal
    true, _, n = demonstration_sequences(split, np.array([1, 0]), 8)
    assert n.tolist() == [2, 1] and int(true[0, 1, 5]) == 1 and int(true[1, 0, 3]) == 4
