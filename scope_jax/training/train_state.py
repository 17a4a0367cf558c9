"""The training state: only arrays, so it jits, checkpoints and compares bit for bit.

The optimiser itself is not stored (it is a function of the config, rebuilt by the step
factories), and no PRNG key is stored: step keys are derived from (seed, step), which is
what makes a resumed run identical to an uninterrupted one.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import optax
from flax import struct


@struct.dataclass
class TrainState:
    step: jnp.ndarray  # int32 scalar: optimiser updates applied so far
    params: Any
    opt_state: Any


def create_train_state(params, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(
        step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params)
    )


def apply_gradients(state: TrainState, grads, optimizer: optax.GradientTransformation):
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return TrainState(step=state.step + 1, params=params, opt_state=opt_state)
