"""The small CEM setting the CEM tests share: random parameters of a model preset with the
command axis cut to 16, and `n` sampled tasks whose subgoal is one of item 0 from an empty
inventory (the employee's starts) or the task itself (the manager's)."""

import dataclasses

import jax
import jax.numpy as jnp

from scope_jax.agents import cem, policies
from scope_jax.env import tasks
from scope_jax.models.config import preset


def small_setup(tokenizer, world, preset_name: str, n: int):
    """(models, agent, employee starts, manager task starts)."""
    config = preset(preset_name, tokenizer.vocab_size)
    narrow = lambda c: dataclasses.replace(c, max_commands=16)  # noqa: E731
    config = dataclasses.replace(config, ewm=narrow(config.ewm), employee=narrow(config.employee),
                                 manager=narrow(config.manager))  # fmt: skip
    models = policies.Models.from_config(config)
    agent = policies.init_params(models, jax.random.key(0), tokenizer.tables)
    keys = jax.random.split(jax.random.key(1), n)
    batch = jax.jit(jax.vmap(lambda k, g: tasks.sample_task(k, world, g)))(keys, jnp.arange(n) * 70)
    counts = jnp.zeros((n, world.n_items), jnp.int32)
    subgoal = counts.at[:, 0].set(1)
    starts = cem.Starts(prev_counts=counts, counts=counts, seen=subgoal, true=subgoal,
                        goal=batch.goal, commands=batch.commands[:, :16])  # fmt: skip
    task_starts = cem.TaskStarts(goal=batch.goal, commands=batch.commands[:, :16])
    return models, agent, starts, task_starts
