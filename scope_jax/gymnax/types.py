"""The gymnax view's pytrees: the task pool in `EnvParams`, the wrapped state, and the
layout of the flat observation vector.

Observation (float32, one flat vector so that any MLP policy and gymnax's own auto-reset,
which selects between two observation *arrays*, take it as is). With I items, M command
slots (`world.max_commands`) and G get slots (`TextCraft.n_get`), in this order:

    [0, I)              counts     the inventory count of every item (item index order)
    [I, 2I)             goal       one-hot of the goal item
    [2I, 2I+M)          commands   the task's command ids, slot by slot, -1 in empty slots
    [2I+M, 2I+2M)       filled     1 where the command slot holds a command, else 0
    [2I+2M, 2I+2M+G)    get_item   the item index each get action gets, -1 in empty slots
    [2I+2M+G, 2I+2M+2G) get_count  how many of it that action gets (0 in empty slots)
    [2I+2M+2G, +K)      mask       only with `mask_in_obs`: the action mask (1 = valid)

`ObsLayout` gives these offsets by name.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct

from scope_jax.env.types import EnvState as CoreState
from scope_jax.env.types import Task


@struct.dataclass
class TaskPool:
    """Tasks a reset draws from (leading axis N), with each task's get actions."""

    task: Task  # goal [N], commands [N, M], n_commands [N]
    get_item: jnp.ndarray  # [N, G] int32 gettable items named by the commands, -1 padded
    get_count: jnp.ndarray  # [N, G] int32 the amount each get action takes


@struct.dataclass
class EnvParams:
    """`pool`: the tasks a reset draws uniformly from (`make_params`); an episode ends on
    crafting the goal or after `max_steps_in_episode` steps; `craft_bonus` is reward shaping
    (added for every successful craft that is not the goal), 0 as in the reference."""

    pool: TaskPool
    max_steps_in_episode: int = 80
    craft_bonus: float = 0.0
    # The sizes of the world the pool was made for (`TextCraft.world_sizes`, static): an
    # env refuses params of another world, whose item and command indices it would read
    # as its own. None: not recorded (params built by hand), not checked.
    world_sizes: tuple[int, ...] | None = struct.field(pytree_node=False, default=None)


@struct.dataclass
class EnvState:
    """The pure env's state (inventory and task) plus the task's get actions."""

    core: CoreState
    get_item: jnp.ndarray  # [G] int32
    get_count: jnp.ndarray  # [G] int32
    time: jnp.ndarray  # [] int32 steps taken (gymnax's name for it)


@dataclasses.dataclass(frozen=True)
class ObsLayout:
    n_items: int
    n_slots: int
    n_get: int
    n_actions: int
    mask_in_obs: bool

    def slices(self) -> dict[str, slice]:
        sizes = [
            ("counts", self.n_items),
            ("goal", self.n_items),
            ("commands", self.n_slots),
            ("filled", self.n_slots),
            ("get_item", self.n_get),
            ("get_count", self.n_get),
        ]
        if self.mask_in_obs:
            sizes.append(("mask", self.n_actions))
        out, start = {}, 0
        for name, size in sizes:
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def size(self) -> int:
        return max(s.stop for s in self.slices().values())
