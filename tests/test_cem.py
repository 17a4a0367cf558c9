"""The jitted employee CEM iteration equals the same iteration run piece by piece."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.agents import cem, policies
from scope_jax.env import tasks
from scope_jax.models.config import preset


@pytest.fixture(scope="module")
def setup(tokenizer, world):
    models = policies.Models.from_config(preset("quick", tokenizer.vocab_size))
    params = policies.init_params(models, jax.random.key(0), tokenizer.tables)
    config = cem.EmployeeCEMConfig(n_rollouts=3, max_steps=2, grad_steps=2, retry=False)
    iteration, optimizer = cem.make_employee_iteration(models, world, tokenizer.tables, config)
    n = 5
    keys = jax.random.split(jax.random.key(1), n)
    batch = jax.vmap(lambda k, g: tasks.sample_task(k, world, g))(keys, jnp.arange(n) * 70)
    counts = jnp.zeros((n, world.n_items), jnp.int32)
    subgoal = counts.at[:, 0].set(1)
    starts = cem.Starts(prev_counts=counts, counts=counts, seen=subgoal, true=subgoal,
                        goal=batch.goal, commands=batch.commands)  # fmt: skip
    return models, params, config, iteration, optimizer, starts, tokenizer.tables, world


def _equal(a, b):
    return all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_one_program_equals_the_python_loop(setup):
    models, params, config, iteration, optimizer, starts, tables, world = setup
    opt_state = optimizer.init(params.employee)
    key = jax.random.key(7)
    new_params, new_opt, metrics = jax.jit(iteration)(params, opt_state, key, starts)

    # The same iteration, one rollout at a time from Python, then the same update.
    k_pick, k_roll, k_train = jax.random.split(key, 3)
    pick = np.asarray(jax.random.randint(k_pick, (config.n_rollouts,), 0, starts.goal.shape[0]))
    keys = jax.random.split(k_roll, config.n_rollouts)
    one = jax.jit(lambda k, b: cem.episode(models, world, tables, config, params, k, b))
    traces = []
    for i, p in enumerate(pick):
        traces.append(one(keys[i], jax.tree.map(lambda x, p=p: x[p], starts)))
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *traces)
    loop_params, loop_opt, loop_metrics = jax.jit(iteration.train_on_traces)(
        params, opt_state, k_train, stacked
    )
    assert float(metrics["subgoal_success"]) == float(np.mean(np.asarray(stacked.reached)))
    assert int(metrics["weighted_tuples"]) == int(loop_metrics["weighted_tuples"])
    assert _equal(new_params.employee, loop_params.employee)
    assert _equal(new_opt, loop_opt)


def test_update_only_when_a_trajectory_succeeded(setup):
    models, params, config, iteration, optimizer, starts, tables, world = setup
    opt_state = optimizer.init(params.employee)
    traces = jax.jit(lambda k: cem.rollouts(models, world, tables, config, params, k, starts))(
        jax.random.key(3)
    )
    train = jax.jit(iteration.train_on_traces)
    failed = traces.replace(reached=jnp.zeros_like(traces.reached))
    same, _, m = train(params, opt_state, jax.random.key(4), failed)
    assert not bool(m["updated"]) and _equal(same.employee, params.employee)
    forced = traces.replace(reached=jnp.ones_like(traces.reached),
                            active=jnp.ones_like(traces.active))  # fmt: skip
    moved, _, m = train(params, opt_state, jax.random.key(4), forced)
    assert bool(m["updated"]) and int(m["weighted_tuples"]) == traces.active.size
    assert not _equal(moved.employee, params.employee)
    # The autoencoder and EWM are frozen.
    assert _equal(moved.autoencoder, params.autoencoder) and _equal(moved.ewm, params.ewm)
    weights = np.asarray(cem.trajectory_weights(forced))
    assert np.allclose(weights, 1.0 / config.max_steps)
