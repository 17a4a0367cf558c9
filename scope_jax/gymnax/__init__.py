"""TextCraft for the JAX RL ecosystem: a gymnax `Environment` over the pure game.

from scope_jax.gymnax import make
env, params = make("TextCraft-v0")
obs, state = env.reset(key, params)
obs, state, reward, done, info = env.step(key, state, action, params)
"""

from __future__ import annotations

from scope_jax.gymnax.env import TextCraft, make_params, pool_from_tasks, reference_tasks
from scope_jax.gymnax.types import EnvParams, EnvState, ObsLayout, TaskPool

ENV_IDS = ("TextCraft-v0",)


def make(env_id: str = "TextCraft-v0", **kwargs):
    """`(env, params)` as `gymnax.make` returns them. Keyword arguments: `mask_in_obs`,
    `n_get`, `world` go to `TextCraft`; the rest (`tasks`, `n_tasks`, `first_seed`,
    `max_steps`, `craft_bonus`) to `make_params`."""
    from scope_jax.errors import ConfigError

    if env_id not in ENV_IDS:
        raise ConfigError(f"unknown environment {env_id!r}; known: {', '.join(ENV_IDS)}")
    env_keys = {"mask_in_obs", "n_get", "world"}
    env = TextCraft(**{k: v for k, v in kwargs.items() if k in env_keys})
    params = make_params(env, **{k: v for k, v in kwargs.items() if k not in env_keys})
    return env, params


__all__ = ["ENV_IDS", "EnvParams", "EnvState", "ObsLayout", "TaskPool", "TextCraft",
           "make", "make_params", "pool_from_tasks", "reference_tasks"]  # fmt: skip
