"""Data parallelism (`scope_jax.parallel`): on 4 forced host devices a sharded CEM
iteration and sharded training equal one device's to float tolerance, and each device
holds a quarter of the batch.  The device count is fixed when JAX starts, so the check
runs in a fresh process (`tests/helpers/sharded_check.py`, started by `conftest.py` as
soon as collection selects these tests)."""

import jax
import numpy as np
import pytest

from scope_jax import parallel


@pytest.fixture(scope="module")
def findings(sharded_findings):
    return sharded_findings


def test_a_sharded_cem_iteration_equals_one_device(findings):
    assert findings["devices"] == 4
    assert findings["cem_params_moved"] > 1e-5  # the updates did change the parameters
    assert findings["cem_state_gap"] < 1e-5
    for name, (single, sharded) in findings["cem_metrics"].items():
        assert np.isclose(single, sharded, rtol=1e-4), name
    assert findings["state_replicated"]
    assert findings["divisible_error"] == (
        "n_rollouts of 6 does not split over 4 devices; choose a multiple of 4"
    )


def test_each_device_holds_a_quarter_of_the_rollouts_and_batches(findings):
    assert findings["rollout_rows_per_device"] == [2, 2, 2, 2]
    assert findings["batch_rows_per_device"] == [2, 2, 2, 2]


def test_sharded_training_equals_one_device(findings):
    assert findings["fit_params_moved"] > 1e-3
    assert findings["fit_params_gap"] < 1e-4
    assert findings["fit_params_devices"] == 4  # parameters replicated on every device


def test_one_device_is_the_same_code_path():
    mesh = parallel.make_mesh(1)
    x = np.arange(6.0).reshape(3, 2)
    placed = parallel.shard_batch({"x": x}, mesh)["x"]
    assert parallel.rows_per_device(placed) == [3]
    assert parallel.shard_batch(x, None) is x and parallel.current_mesh() is None
    with parallel.use_mesh(mesh):
        assert parallel.current_mesh() is mesh
    assert parallel.current_mesh() is None
    assert np.array_equal(jax.jit(lambda a: parallel.constrain_batch(a, None) * 2)(x), 2 * x)


def test_bad_device_counts_and_batches_are_named():
    with pytest.raises(ValueError, match="--devices 99: this process sees"):
        parallel.make_mesh(99)
    with pytest.raises(ValueError, match="process_id 3 is not in"):
        parallel.initialize_distributed("localhost:1234", 2, 3)
    mesh = parallel.make_mesh(1)
    parallel.check_divisible(5, mesh, "n_rollouts")  # one device divides everything
