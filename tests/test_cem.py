"""CEM iterations: one jitted program equals the same iteration run piece by piece, and the
appendix's buffer, replay mix, kept failures and EMA do what they say."""

import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.cem_setup import small_setup  # tests/ is on sys.path (rootdir conftest)

from scope_jax.agents import cem, policies
from scope_jax.pipeline import starts as starts_lib

SMALL = cem.CEMConfig(n_rollouts=3, max_steps=2, updates_per_rollout=2, batch_size=4,
                      buffer_size=16, replay_after=8, retry=False)  # fmt: skip


# Every trajectory a tuple source: the setting of the tests that run the employee's iteration.
KEEP_ALL = dataclasses.replace(SMALL, keep_failed=1.0)


@pytest.fixture(scope="module")
def setup(tokenizer, world):
    models, agent, starts, task_starts = small_setup(tokenizer, world, "smoke", 5)
    return models, agent, starts, task_starts, tokenizer.tables, world


@pytest.fixture(scope="module")
def keep_all(setup):
    """`(init, iteration, jitted iteration)` for KEEP_ALL, made once for the module: the
    tests that run it share one trace and one compile (the suite is compile-bound)."""
    models, _, _, _, tables, world = setup
    init, iteration = cem.make_iteration(models, world, tables, KEEP_ALL, "employee")
    return init, iteration, jax.jit(iteration)


def _equal(a, b):
    return all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def _assert_same_to_rounding(a, b):
    """Integer leaves equal; float leaves equal to float32 rounding.  For two different
    programs computing the same thing (XLA may order a sum's terms otherwise in each); a
    different tuple, key or update would move the parameters by about the learning rate
    (1e-4 a step), three orders above `atol`."""
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
        else:
            np.testing.assert_array_equal(x, y)


def test_one_program_equals_the_python_loop(setup, keep_all):
    models, agent, starts, _, tables, world = setup
    config = KEEP_ALL
    init, iteration, run = keep_all
    state = init(agent.employee)
    key = jax.random.key(7)
    new_state, metrics = run(state, agent, key, starts)

    # The same iteration, one episode at a time from Python, then the same learning step.
    k_pick, k_roll, k_learn = jax.random.split(key, 3)
    pick = np.asarray(jax.random.randint(k_pick, (config.n_rollouts,), 0, starts.goal.shape[0]))
    keys = jax.random.split(k_roll, config.n_rollouts)
    one = jax.jit(lambda k, b: cem.employee_episode(models, world, tables, config, agent, k, b))
    traces = [one(keys[i], jax.tree.map(lambda x, p=p: x[p], starts)) for i, p in enumerate(pick)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *traces)
    encode = jax.vmap(lambda c: policies.encode_counts(models, agent, tables, c))

    def tuples_fn(weights):
        return cem._tuples_of_views(models, agent, tables, stacked.view, stacked.tokens, weights,
                                    lambda v: encode(v.target))  # fmt: skip

    loop_state, loop_metrics = jax.jit(
        lambda s, k: iteration.learn(s, agent, k, stacked.reached, stacked.active, tuples_fn)
    )(state, k_learn)
    assert float(metrics["success"]) == float(np.mean(np.asarray(stacked.reached)))
    assert int(metrics["weighted_tuples"]) == int(loop_metrics["weighted_tuples"]) > 0
    assert int(metrics["updates"]) == config.updates_per_rollout
    _assert_same_to_rounding(new_state, loop_state)
    # The update is far above the tolerance: a wrong update could not pass for rounding.
    pairs = zip(jax.tree.leaves(new_state.params), jax.tree.leaves(state.params), strict=True)
    moved = max(float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in pairs)
    assert moved > 1e-5, moved


def test_no_update_when_nothing_succeeded_or_was_kept(setup):
    models, agent, starts, _, tables, world = setup
    config = dataclasses.replace(SMALL, keep_failed=0.0)
    init, iteration = cem.make_iteration(models, world, tables, config, "employee")
    # An EMA apart from the parameters (as after some iterations), to see what it does.
    state = init(agent.employee)
    state = state.replace(ema=jax.tree.map(lambda x: 0.5 * x, state.ema))
    failed = starts.replace(true=starts.true.at[:, 0].set(10**6))  # unreachable subgoals
    new_state, metrics = jax.jit(iteration)(state, agent, jax.random.key(3), failed)
    assert float(metrics["success"]) == 0.0 and int(metrics["updates"]) == 0
    assert _equal(new_state.params, state.params) and _equal(new_state.opt_state, state.opt_state)
    # The EMA still takes its step toward the (unchanged) parameters, once per iteration;
    # to within rounding (XLA may fuse the two products into one multiply-add).
    tau = config.ema_tau
    for new, old, p in zip(*map(jax.tree.leaves, (new_state.ema, state.ema, state.params)),
                           strict=True):  # fmt: skip
        np.testing.assert_allclose(new, (1 - tau) * old + tau * p, rtol=1e-6, atol=1e-7)
    assert not _equal(new_state.ema, state.ema)
    assert int(new_state.filled) == 0 and int(new_state.iteration) == 1


def test_buffer_appends_then_replaces_random_slots():
    buffer = cem.empty_tuples(4, 2, 3, 5)
    fresh = cem.empty_tuples(6, 2, 3, 5)
    fresh = fresh.replace(weight=jnp.array([1.0, 0.0, 2.0, 0.0, 3.0, 0.0]),
                          tokens=jnp.arange(6)[:, None] * jnp.ones((6, 5), jnp.int32))  # fmt: skip
    buffer, filled = cem.add_to_buffer(buffer, jnp.int32(0), fresh, jax.random.key(0))
    assert int(filled) == 3
    assert np.asarray(buffer.tokens[:3, 0]).tolist() == [0, 2, 4]  # only weighted tuples
    assert np.asarray(buffer.weight).tolist() == [1.0, 2.0, 3.0, 0.0]
    # Full: the next weighted tuples go to random slots, the buffer stays at its size.
    buffer, filled = cem.add_to_buffer(buffer, filled, fresh, jax.random.key(1))
    assert int(filled) == 4
    assert set(np.asarray(buffer.tokens[:, 0]).tolist()) <= {0, 2, 4}
    assert np.all(np.asarray(buffer.weight) > 0)


def test_trajectory_weights_are_reciprocal_lengths():
    active = jnp.array([[1, 1, 0, 0], [1, 1, 1, 1], [1, 0, 0, 0]], bool)
    weights = np.asarray(cem.trajectory_weights(active, jnp.array([True, True, False])))
    assert np.allclose(weights[0], [0.5, 0.5, 0, 0]) and np.allclose(weights[1], 0.25)
    assert np.all(weights[2] == 0)


def test_replay_mix_starts_after_the_threshold_and_ema_smooths(setup, keep_all):
    _, agent, starts, _, _, _ = setup
    config = KEEP_ALL
    init, _, run = keep_all
    tau = config.ema_tau  # 0.1: unlike 0.5, a formula with tau and 1 - tau swapped fails
    state = init(agent.employee)
    replaying = []
    for i in range(4):
        previous = state
        state, metrics = run(state, agent, jax.random.key(10 + i), starts)
        replaying.append(bool(metrics["replaying"]))
        # ema = (1 - tau) * old ema + tau * new params, leaf by leaf.
        leaf = lambda t: jax.tree.leaves(t)[0]  # noqa: E731
        np.testing.assert_allclose(
            leaf(state.ema),
            (1 - tau) * leaf(previous.ema) + tau * leaf(state.params),
            rtol=1e-6,
        )
    filled = int(state.filled)
    assert filled == min(16, filled) and filled >= config.replay_after
    assert replaying[-1] and not replaying[0]


def test_exploration_replaces_actions_at_its_rate(setup, world, tokenizer):
    models, agent, starts, _, tables, _ = setup

    def fixed(key, view):
        tokens = jnp.zeros(12, jnp.int32)
        from scope_jax.text.parse import parse_action

        return tokens, parse_action(tables, tokens)

    act = cem.exploring_employee(fixed, world, tables, 0.25)
    view = jax.tree.map(lambda x: x[0], _views(starts))
    keys = jax.random.split(jax.random.key(0), 2000)
    tokens, _ = jax.jit(jax.vmap(lambda k: act(k, view)))(keys)
    explored = np.asarray(tokens).any(-1).mean()
    assert 0.2 < explored < 0.3


def _views(starts):
    from scope_jax.agents.rollout import AgentView

    return AgentView(counts=starts.counts, prev_counts=starts.prev_counts, target=starts.seen,
                     goal=starts.goal, commands=starts.commands)  # fmt: skip


def test_manager_iteration_in_the_mwm_runs_and_is_deterministic(setup):
    models, agent, _, task_starts, tables, world = setup
    config = cem.manager_cem(n_rollouts=2, subgoal_budget=2, max_steps=2, updates_per_rollout=1,
                             batch_size=4, buffer_size=16, replay_after=8, keep_failed=1.0,
                             retry=False)  # fmt: skip
    init, iteration = cem.make_iteration(models, world, tables, config, "manager")
    run = jax.jit(iteration)
    state = init(agent.manager)
    a, ma = run(state, agent, jax.random.key(5), task_starts)
    b, mb = run(state, agent, jax.random.key(5), task_starts)
    assert _equal(a, b) and _equal(ma, mb)
    assert int(ma["weighted_tuples"]) > 0 and int(ma["updates"]) == 1
    assert not _equal(a.params, state.params)
    # The state learns the manager alone: its parameters have the manager's tree and its
    # buffer the manager's token width (the employee is an input, `agent`, that the
    # iteration cannot hand back changed).
    assert jax.tree.structure(a.params) == jax.tree.structure(agent.manager)
    assert a.buffer.tokens.shape == (16, models.manager.config.max_len)
    # The stage's MWM figure before and after (other parameters): one compiled program.
    figures = [starts_lib.mwm_success(models, agent.replace(manager=p), world, tables, config,
                                      task_starts, jax.random.key(6))
               for p in (state.params, a.params)]  # fmt: skip
    assert starts_lib.mwm_episodes(models, world, tables, config, None)._cache_size() == 1
    assert all(len(solved) == task_starts.goal.shape[0] for _, solved in figures)


def test_selecting_the_successes_is_what_lifts_an_employee_that_never_reaches(setup):
    """The CEM's mechanism on a one-task case: an untrained employee whose greedy episodes
    never reach the subgoal {x: 1} (x, a gettable item the task's commands name) in the
    true env, and explored rollouts (half the actions random) that reach it about one time
    in twenty. Imitating the successes (the paper's CEM, no failure kept) makes the greedy
    employee, and the EMA a stage hands on, reach it from every start; the same iterations
    imitating every trajectory at one weight (no selection) teach it nothing."""
    from scope_jax.env.types import Task
    from scope_jax.gymnax.env import get_table

    models, agent, starts, _, tables, world = setup
    one = jax.tree.map(lambda x: x[0], starts)
    task = Task(goal=one.goal, commands=one.commands,
                n_commands=jnp.sum(one.commands >= 0).astype(jnp.int32))  # fmt: skip
    item = int(get_table(world, task, 16)[0][0])
    n = 4
    empty = jnp.zeros((n, world.n_items), jnp.int32)
    subgoal = empty.at[:, item].set(1)
    task_starts = cem.Starts(prev_counts=empty, counts=empty, seen=subgoal, true=subgoal,
                             goal=jnp.repeat(one.goal[None], n),
                             commands=jnp.repeat(one.commands[None], n, axis=0))  # fmt: skip

    def greedy_success(params):
        figures = starts_lib.employee_subgoal_success(
            models, agent.replace(employee=params), tables, world, task_starts,
            jax.random.key(5), 8)  # fmt: skip
        return float(figures["subgoal_success"])

    def train(keep_failed):
        config = cem.CEMConfig(n_rollouts=64, max_steps=8, updates_per_rollout=4,
                               batch_size=32, buffer_size=256, replay_after=10**6,
                               exploration=0.5, learning_rate=1e-2, retry=False,
                               world_model="true_env", keep_failed=keep_failed,
                               learn_invalid_steps=False)  # fmt: skip
        init, iteration = cem.make_iteration(models, world, tables, config, "employee")
        run, state = jax.jit(iteration), init(agent.employee)
        explored = []
        for i in range(50):
            state, metrics = run(state, agent, jax.random.fold_in(jax.random.key(9), i),
                                 task_starts)  # fmt: skip
            explored.append(float(metrics["success"]))
        return state, explored

    assert greedy_success(agent.employee) == 0.0
    selected, explored = train(keep_failed=0.0)
    assert 0.0 < np.mean(explored) < 0.2  # successes to learn from, rare
    assert greedy_success(selected.params) == 1.0
    assert greedy_success(selected.ema) == 1.0
    everything, _ = train(keep_failed=1.0)
    assert greedy_success(everything.params) == 0.0
    assert greedy_success(everything.ema) == 0.0


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="ema_tau"):
        cem.CEMConfig(ema_tau=0.0)
    with pytest.raises(ValueError, match="unknown CEM role"):
        cem.make_iteration(None, None, None, SMALL, "boss")


def test_an_interrupted_cem_run_resumes_bit_for_bit(setup, keep_all, tmp_path, tokenizer,
                                                    caplog):  # fmt: skip
    """3 iterations straight == 1 iteration, a crash, then a resumed run to 3; and the
    straight run compiles its iteration once."""
    from scope_jax.pipeline.cem_loop import run_cem

    models, agent, starts, _, _, _ = setup
    init, iteration, _ = keep_all
    identity = {"test": 1}
    # Committed to the device, as parameters restored from a checkpoint are: the start
    # state's empty buffer is not, the iteration's outputs are, and without
    # `parallel.place` the second iteration compiled the program again (each CEM stage
    # compiled it twice).
    agent = jax.device_put(agent, jax.devices()[0])

    def run(folder, iterations, crash_after=None):
        def hook(i, state):
            if crash_after is not None and i == crash_after:
                raise KeyboardInterrupt

        return run_cem(str(folder), iteration, init(agent.employee), agent, starts,
                       iterations, jax.random.key(0), models.employee.config, tokenizer.vocab,
                       1, identity, "test", progress=False, on_iteration=hook)  # fmt: skip

    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        straight, history = run(tmp_path / "a", 3)
    compiles = [r for r in caplog.records if r.getMessage().startswith("Compiling jit(iteration)")]
    assert len(compiles) == 1, [r.getMessage()[:80] for r in compiles]
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b", 3, crash_after=2)
    resumed, resumed_history = run(tmp_path / "b", 3)
    assert _equal(straight, resumed)
    assert [r["iteration"] for r in resumed_history] == [1, 2, 3]
    assert [r["loss"] for r in resumed_history] == [r["loss"] for r in history]
    with pytest.raises(Exception, match="another run"):
        run_cem(str(tmp_path / "b"), iteration, init(agent.employee), agent, starts, 4,
                jax.random.key(0), models.employee.config, tokenizer.vocab, 1, {"test": 2}, "t",
                   progress=False)  # fmt: skip


def test_a_stop_request_ends_cem_between_iterations_and_resumes_bit_for_bit(
    setup, keep_all, tmp_path, tokenizer
):
    """Ctrl-C's flag (`interrupts.request`) after iteration 1 of 3, checkpoints every 2: the
    loop checkpoints iteration 1 (not on the schedule) and stops; resumed, it ends as the
    uninterrupted run does."""
    from scope_jax import interrupts
    from scope_jax.pipeline.cem_loop import run_cem
    from scope_jax.training.checkpoint import checkpoint_steps

    models, agent, starts, _, _, _ = setup
    init, iteration, _ = keep_all

    def run(folder, hook=None):
        return run_cem(str(folder), iteration, init(agent.employee), agent, starts, 3,
                       jax.random.key(0), models.employee.config, tokenizer.vocab, 2,
                       {"test": 1}, "test", progress=False, on_iteration=hook)  # fmt: skip

    def stop_after_1(i, state):
        if i == 1:
            interrupts.request()

    straight, history = run(tmp_path / "a")
    try:
        with pytest.raises(interrupts.Interrupted):
            run(tmp_path / "b", stop_after_1)
    finally:
        interrupts.clear()
    assert checkpoint_steps(tmp_path / "b" / "checkpoints") == [1]
    resumed, resumed_history = run(tmp_path / "b")
    assert _equal(straight, resumed)
    assert [r["loss"] for r in resumed_history] == [r["loss"] for r in history]
