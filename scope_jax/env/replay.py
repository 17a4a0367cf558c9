"""Re-executing recorded actions in the true env (states are recomputed, never stored)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from scope_jax.env.core import reset, step
from scope_jax.env.types import Action, Task
from scope_jax.world.compiled import World


def action_from_fields(kind, item, count, inputs, input_counts, n_inputs) -> Action:
    """An `Action` from stored per-step fields (any integer dtypes)."""
    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    return Action(
        kind=i32(kind),
        item=i32(item),
        count=i32(count),
        inputs=i32(inputs),
        input_counts=i32(input_counts),
        n_inputs=i32(n_inputs),
        bad_input=jnp.full(jnp.shape(kind), -1, jnp.int32),
    )


def replay_counts(world: World, goal, actions: Action, length):
    """Inventories before each step and after the last (`[T + 1, I]`, frozen after
    `length`) and each step's validity (`[T]`, False after `length`) of one trajectory
    whose actions have a leading [T] axis. Crafts are not checked against task commands
    (the demonstrations were recorded without `strict_commands`)."""
    task = Task(goal=jnp.int32(goal), commands=jnp.full((1,), -1, jnp.int32),
                n_commands=jnp.int32(0))  # fmt: skip
    start = reset(world, task)

    def body(state, xs):
        t, action = xs
        new_state, result = step(world, state, action)
        live = t < length
        state = jax.tree.map(lambda a, b: jnp.where(live, a, b), new_state, state)
        return state, (state.counts, result.valid & live)

    steps = jnp.arange(actions.kind.shape[0])
    _, (after, valid) = jax.lax.scan(body, start, (steps, actions))
    return jnp.concatenate([start.counts[None], after]), valid
