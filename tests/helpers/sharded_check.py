"""Run in a fresh process with 4 forced host devices (tests/test_parallel.py): a sharded
CEM iteration and sharded training equal one device's, and each device holds 1/4 of the
batch.  Prints one JSON object of findings for the test to assert on."""

import dataclasses
import json
import sys

import jax
import numpy as np
from cem_setup import small_setup  # tests/helpers, this script's folder

from scope_jax import parallel
from scope_jax.agents import cem
from scope_jax.models.config import preset
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.training import fit, make_training
from scope_jax.training.loops import init_key
from scope_jax.world.compiled import default_world


def max_gap(a, b) -> float:
    gaps = [
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        if np.size(x)
    ]
    return max(gaps)


def main() -> None:
    n_dev = len(jax.devices())
    tokenizer, world = default_tokenizer(), default_world()
    models, agent, starts, _ = small_setup(tokenizer, world, "smoke", 8)
    small = cem.CEMConfig(
        n_rollouts=8,
        max_steps=2,
        updates_per_rollout=2,
        batch_size=8,
        buffer_size=32,
        replay_after=8,
        retry=False,
        keep_failed=1.0,
    )
    mesh = parallel.make_mesh(4)
    key = jax.random.key(7)

    init, one = cem.make_iteration(models, world, tokenizer.tables, small, "employee")
    state = init(agent.employee)
    single_state, single_metrics = jax.jit(one)(state, agent, key, starts)
    single_state, single_metrics = jax.jit(one)(single_state, agent, jax.random.key(8), starts)

    _, sharded = cem.make_iteration(models, world, tokenizer.tables, small, "employee", mesh=mesh)
    rep_state, rep_agent, rep_starts = parallel.replicate((state, agent, starts), mesh)
    shard_state, shard_metrics = jax.jit(sharded)(rep_state, rep_agent, key, rep_starts)
    shard_state, shard_metrics = jax.jit(sharded)(shard_state, rep_agent, jax.random.key(8),
                                                  rep_starts)  # fmt: skip

    # Where the rollout lives: the per-trajectory success of the sharded collector.
    reached = jax.jit(
        lambda b: sharded.collect(rep_agent, key, parallel.constrain_batch(b, mesh))[0]
    )(rep_starts)

    # Training: two epochs of `fit` on one device, then on the mesh.
    config = preset("smoke", tokenizer.vocab_size)
    training = make_training(config.autoencoder)
    rng = np.random.default_rng(0)
    data = {"tokens": rng.integers(4, tokenizer.vocab_size, (32, config.autoencoder.max_len),
                                   dtype=np.int32)}  # fmt: skip
    fit_one, _ = fit(training, data, epochs=2, seed=3, batch_size=8, progress=False)
    with parallel.use_mesh(mesh):
        fit_mesh, _ = fit(training, data, epochs=2, seed=3, batch_size=8, progress=False)
    placed = parallel.shard_batch({"tokens": data["tokens"][:8]}, mesh)["tokens"]

    try:
        cem.make_iteration(
            models,
            world,
            tokenizer.tables,
            dataclasses.replace(small, n_rollouts=6),
            "employee",
            mesh=mesh,
        )
        divisible_error = None
    except ValueError as error:
        divisible_error = str(error)

    print(
        json.dumps(
            {
                "divisible_error": divisible_error,
                "devices": n_dev,
                "cem_state_gap": max_gap(single_state, shard_state),
                "cem_params_moved": max_gap(state.params, single_state.params),
                "cem_metrics": {
                    k: [float(single_metrics[k]), float(shard_metrics[k])]
                    for k in ("success", "weighted_tuples", "updates", "loss")
                },
                "rollout_rows_per_device": parallel.rows_per_device(reached),
                # Every parameter whole on every device (a shard's shape equal to the
                # array's; a scalar like `filled` would be equal whatever the sharding).
                "state_replicated": all(
                    leaf.sharding.is_fully_replicated
                    and len(leaf.addressable_shards) == n_dev
                    and all(s.data.shape == leaf.shape for s in leaf.addressable_shards)
                    for leaf in jax.tree.leaves(shard_state.params)
                ),
                "fit_params_gap": max_gap(fit_one.params, fit_mesh.params),
                "fit_params_moved": max_gap(training.init(init_key(3)).params, fit_one.params),
                "fit_params_devices": len(jax.tree.leaves(fit_mesh.params)[0].devices()),
                "batch_rows_per_device": parallel.rows_per_device(placed),
            }
        )
    )


if __name__ == "__main__":
    sys.exit(main())
