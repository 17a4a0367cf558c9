"""Data parallelism over a device mesh, with JAX's own SPMD (`jax.sharding`).

One mesh axis, `"batch"`: batches of examples, of CEM rollouts and of drawn CEM update rows
are split along their leading axis across the devices; parameters, optimiser states and
the replay buffer are replicated; XLA inserts the gradient all-reduce.  The code path is
the same on one device (a mesh of one), so nothing else in the library branches on it.

    mesh = parallel.make_mesh(4)                 # the first 4 devices
    with parallel.use_mesh(mesh):                # `fit` and the CEM stages read it
        run_pipeline(...)

    batch = parallel.shard_batch(batch, mesh)    # [B, ...] -> B/4 rows per device
    params = parallel.replicate(params, mesh)

Several hosts: call `initialize_distributed(...)` (a thin wrapper of
`jax.distributed.initialize`) first in every process; `jax.devices()` is then every host's
devices, and `shard_batch` builds each global array from the rows its host addresses (each
process holds the same global batch: the data are a deterministic function of the seed).

Results match one device to float tolerance, not bit for bit: a sum split over devices
adds in another order.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from scope_jax.errors import ConfigError

BATCH_AXIS = "batch"
_CURRENT: contextvars.ContextVar[Mesh | None] = contextvars.ContextVar("mesh", default=None)


def make_mesh(n_devices: int | None = None) -> Mesh:
    """A one-axis ("batch") mesh over the first `n_devices` devices (default: all)."""
    devices = jax.devices()
    n = len(devices) if n_devices is None else int(n_devices)
    if n < 1:
        raise ConfigError(f"--devices {n}: give at least 1 device (or leave --devices out)")
    if n > len(devices):
        raise ConfigError(
            f"--devices {n}: this process sees {len(devices)} device(s) "
            f"({jax.default_backend()}); on a CPU, XLA_FLAGS="
            f"--xla_force_host_platform_device_count={n} makes {n} host devices"
        )
    return Mesh(np.array(devices[:n]), (BATCH_AXIS,))


@contextlib.contextmanager
def use_mesh(mesh: Mesh | None):
    """Within the block, `current_mesh()` is `mesh` (None: one device, no sharding)."""
    token = _CURRENT.set(mesh)
    try:
        yield mesh
    finally:
        _CURRENT.reset(token)


def current_mesh() -> Mesh | None:
    return _CURRENT.get()


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def check_divisible(n: int, mesh: Mesh, what: str) -> None:
    size = mesh.devices.size
    if n % size:
        raise ConfigError(f"{what} of {n} does not split over {size} devices; "
                         f"choose a multiple of {size}")  # fmt: skip


def shard_batch(tree, mesh: Mesh | None):
    """Every leaf `[B, ...]` placed with B/n rows per device (unchanged without a mesh)."""
    if mesh is None:
        return tree
    sharding = batch_sharding(mesh)

    def place(x):
        x = np.asarray(x)
        check_divisible(x.shape[0], mesh, "a batch")
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(place, tree)


def replicate(tree, mesh: Mesh | None):
    """Every leaf copied to every device of the mesh (unchanged without a mesh)."""
    if mesh is None:
        return tree
    return jax.device_put(tree, replicated_sharding(mesh))


def place(tree, mesh: Mesh | None):
    """The state a loop feeds back to its jitted step, placed as the step's outputs are:
    replicated over the mesh, or (no mesh) committed to the default device.

    A jitted function's cache key includes whether each argument is committed to a
    device. A leaf made outside jit (an empty replay buffer, a fresh Adam count) is not,
    while the step's output that replaces it is (when any input was, e.g. parameters
    restored from a checkpoint), so the second call would compile the whole program
    again: measured at the quick preset, 12 and 16 s more per CEM stage."""
    if mesh is None:
        return jax.device_put(tree, jax.devices()[0])
    return replicate(tree, mesh)


def constrain_batch(tree, mesh: Mesh | None):
    """Inside a jitted function: ask XLA to split every leaf's leading axis over the mesh
    (a no-op without a mesh, so one code path serves both)."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, batch_sharding(mesh))


def constrain_replicated(tree, mesh: Mesh | None):
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, replicated_sharding(mesh))


def rows_per_device(array: jax.Array) -> list[int]:
    """How many leading-axis rows each addressable device holds."""
    return [shard.data.shape[0] for shard in array.addressable_shards]


def initialize_distributed(coordinator_address: str, num_processes: int, process_id: int,
                           **kwargs) -> None:  # fmt: skip
    """Several hosts, one program: call once per process, before any JAX computation."""
    if not 0 <= process_id < num_processes:
        raise ConfigError(f"process_id {process_id} is not in [0, {num_processes})")
    jax.distributed.initialize(coordinator_address=coordinator_address,
                               num_processes=num_processes, process_id=process_id,
                               **kwargs)  # fmt: skip
