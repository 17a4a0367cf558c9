"""Random actions and subgoals of a task, in JAX: the EWM's balance set and CEM exploration.

One rule serves both users, so the world model is trained on the same kind of random
action the CEM later explores with (and that the demonstrations inject, `data/demos.py`):

* a random action is, with probability 1/2, one of the task's commands as written (its
  tag slots stay tags, so it may be invalid), else a get of 1-4 of an item named by that
  command (its output or an input that is an item, not a tag);
* a random subgoal (the manager's exploration) is {item: 1} for an item named by a random
  command of the task.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from scope_jax.env.types import Action, ActionKind
from scope_jax.text.parse import parse_action
from scope_jax.text.render import render_action, render_command
from scope_jax.text.tokenizer import Tables
from scope_jax.world.compiled import World


def _random_command(tables: Tables, key, commands, length: int):
    n_commands = jnp.sum(commands >= 0)
    command = commands[jax.random.randint(key, (), 0, jnp.maximum(n_commands, 1))]
    tokens = render_command(tables, jnp.maximum(command, 0), length)
    return tokens, parse_action(tables, tokens)


def _named_item(world: World, key, craft: Action):
    """A random item named by a parsed command: its output or an input that is an item."""
    names = jnp.concatenate([craft.item[None], craft.inputs])
    named = (names >= 0) & (names < world.n_items)
    pick = jax.random.categorical(key, jnp.where(named, 0.0, -jnp.inf))
    return names[pick].astype(jnp.int32)


def random_action_tokens(world: World, tables: Tables, key, commands, length: int):
    """Tokens [length] of a random action for a task's command ids ([M], -1 padded)."""
    k_kind, k_cmd, k_item, k_count = jax.random.split(key, 4)
    command_tokens, craft = _random_command(tables, k_cmd, commands, length)
    get = Action(
        kind=jnp.int32(ActionKind.GET), item=_named_item(world, k_item, craft),
        count=jax.random.randint(k_count, (), 1, 5), inputs=jnp.full_like(craft.inputs, -1),
        input_counts=jnp.zeros_like(craft.inputs), n_inputs=jnp.int32(0),
        bad_input=jnp.int32(-1),
    )  # fmt: skip
    get_tokens = render_action(tables, get, length)
    return jnp.where(jax.random.bernoulli(k_kind), command_tokens, get_tokens)


def random_subgoal(world: World, tables: Tables, key, commands, length: int):
    """A count vector [I]: {item: 1} for an item named by a random command of the task."""
    k_cmd, k_item = jax.random.split(key)
    _, craft = _random_command(tables, k_cmd, commands, length)
    item = _named_item(world, k_item, craft)
    return jnp.zeros(world.n_items, jnp.int32).at[item].set(1)
