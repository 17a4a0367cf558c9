"""Employee world model (paper App. B.2): is an action valid in a state, given the task?

Input: 64-d autoencoder latents laid out as one sequence
    [CLS] cmd_1 .. cmd_M (masked) state_{t-1} state_t action
Each latent is projected to d_model and gets a learned type embedding (command, previous
state, state, action); commands are a set, so there is no positional embedding. A 2-layer
**pre-LN** Transformer encoder (LayerNorm before attention and feed-forward, a final
LayerNorm; chosen because it trains stably without warm-up) reads it, and the [CLS] output
gives the logit of "valid". The next state itself is computed symbolically elsewhere.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from scope_jax.models.config import EWMConfig

TYPE_COMMAND, TYPE_STATE_PREV, TYPE_STATE, TYPE_ACTION = range(4)


@struct.dataclass
class EWMInputs:
    commands: jax.Array  # [..., M, d] latents of the task's commands
    command_mask: jax.Array  # [..., M] bool, False for padding
    state_prev: jax.Array  # [..., d] latent of s_{t-1}
    state: jax.Array  # [..., d] latent of s_t
    action: jax.Array  # [..., d] latent of a_t

    @classmethod
    def from_batch(cls, batch) -> EWMInputs:
        return cls(**{f: batch[f] for f in cls.__dataclass_fields__})


class EncoderBlock(nn.Module):
    d_model: int
    n_heads: int
    ff_dim: int
    dropout: float

    @nn.compact
    def __call__(self, x, key_mask, train: bool):
        attention_mask = key_mask[..., None, None, :]  # every query sees the valid keys
        h = nn.LayerNorm()(x)
        h = nn.MultiHeadDotProductAttention(
            num_heads=self.n_heads, qkv_features=self.d_model, dropout_rate=self.dropout
        )(h, h, mask=attention_mask, deterministic=not train)
        x = x + nn.Dropout(self.dropout)(h, deterministic=not train)
        h = nn.LayerNorm()(x)
        h = nn.Dense(self.ff_dim)(h)
        h = nn.relu(h)  # as PyTorch's TransformerEncoderLayer
        h = nn.Dropout(self.dropout)(h, deterministic=not train)
        h = nn.Dense(self.d_model)(h)
        return x + nn.Dropout(self.dropout)(h, deterministic=not train)


class EWMModule(nn.Module):
    config: EWMConfig

    @nn.compact
    def __call__(self, inputs: EWMInputs, train: bool = False) -> jax.Array:
        c = self.config
        singles = jnp.stack([inputs.state_prev, inputs.state, inputs.action], axis=-2)
        latents = jnp.concatenate([inputs.commands, singles], axis=-2)
        m = inputs.commands.shape[-2]
        types = jnp.array([TYPE_COMMAND] * m + [TYPE_STATE_PREV, TYPE_STATE, TYPE_ACTION])
        x = nn.Dense(c.d_model, name="project")(latents)
        x = x + nn.Embed(4, c.d_model, name="type_embed")(types)
        cls = self.param("cls", nn.initializers.normal(0.02), (c.d_model,))
        x = jnp.concatenate([jnp.broadcast_to(cls, x.shape[:-2] + (1, c.d_model)), x], -2)
        ones = jnp.ones(inputs.command_mask.shape[:-1] + (1,), bool)
        key_mask = jnp.concatenate([ones, inputs.command_mask.astype(bool), ones, ones, ones], -1)
        x = nn.Dropout(c.dropout)(x, deterministic=not train)
        for layer in range(c.n_layers):
            x = EncoderBlock(c.d_model, c.n_heads, c.ff_dim, c.dropout, name=f"block_{layer}")(
                x, key_mask, train
            )
        x = nn.LayerNorm(name="final_norm")(x[..., 0, :])
        return nn.Dense(1, name="head")(x)[..., 0]


# The facade's methods are jitted with the (hashable, frozen) facade static, so eager
# calls compile once per shape; inside an outer jit or vmap they are simply inlined.
_jit_method = functools.partial(jax.jit, static_argnums=0)


@dataclass(frozen=True)
class EWM:
    """Pure functions of the validity classifier for one config."""

    config: EWMConfig

    @property
    def module(self) -> EWMModule:
        return EWMModule(self.config)

    def example_inputs(self, batch_shape=(1,)) -> EWMInputs:
        c = self.config
        z = jnp.zeros(batch_shape + (c.latent_dim,))
        return EWMInputs(
            commands=jnp.zeros(batch_shape + (c.max_commands, c.latent_dim)),
            command_mask=jnp.ones(batch_shape + (c.max_commands,), bool),
            state_prev=z,
            state=z,
            action=z,
        )

    @_jit_method
    def init(self, key: jax.Array):
        return self.module.init(key, self.example_inputs())["params"]

    @_jit_method
    def logit(self, params, inputs: EWMInputs, key: jax.Array | None = None) -> jax.Array:
        """Logit [...] of "valid"; dropout is on when a key is given (training)."""
        if key is None:
            return self.module.apply({"params": params}, inputs)
        return self.module.apply({"params": params}, inputs, True, rngs={"dropout": key})

    @_jit_method
    def valid_probability(self, params, inputs: EWMInputs) -> jax.Array:
        return jax.nn.sigmoid(self.logit(params, inputs))

    @_jit_method
    def loss(self, params, inputs: EWMInputs, valid: jax.Array, key=None):
        """Mean binary cross-entropy, an invalid example weighted `config.invalid_weight`
        (a valid one 1), and batch metrics ("positive" = invalid, the class the CEM must not
        miss)."""
        logits = self.logit(params, inputs, key)
        labels = valid.astype(jnp.float32)
        bce = optax.sigmoid_binary_cross_entropy(logits, labels)
        if self.config.invalid_weight != 1.0:  # (1.0: the plain mean, as it always was)
            bce = jnp.where(valid.astype(bool), 1.0, self.config.invalid_weight) * bce
        loss = jnp.mean(bce)
        return loss, validity_counts(logits, valid) | {"loss": loss}


def validity_counts(logits: jax.Array, valid: jax.Array) -> dict[str, jax.Array]:
    """Accuracy and the confusion counts of "invalid" (summable across batches)."""
    predicted_invalid = logits < 0
    invalid = ~valid.astype(bool)
    return {
        "accuracy": jnp.mean(predicted_invalid == invalid),
        "true_invalid": jnp.sum(predicted_invalid & invalid),
        "false_invalid": jnp.sum(predicted_invalid & ~invalid),
        "missed_invalid": jnp.sum(~predicted_invalid & invalid),
    }


def calibrate_threshold(logits, valid, max_false_reject: float = 0.02) -> float:
    """The acceptance threshold t (accept an action iff its logit > t) of highest accuracy
    on labelled transitions among those that reject at most `max_false_reject` of the
    valid ones; ties go to the lowest t (fewest valid actions rejected).

    Pure numpy on held-out `logits` [N] and `valid` [N] labels. The candidates are every
    midpoint between consecutive distinct logits and one below the lowest (accept all),
    so the result is exact on the given set. A set without valid examples has no
    false rejects: the accuracy alone decides."""
    logits = np.asarray(logits, np.float64).reshape(-1)
    valid = np.asarray(valid).astype(bool).reshape(-1)
    if logits.shape != valid.shape or logits.size == 0:
        raise ValueError(f"calibrate_threshold: logits {logits.shape} and valid {valid.shape} "
                         "must be one non-empty [N] each")  # fmt: skip
    if not 0.0 <= max_false_reject <= 1.0:
        raise ValueError(f"max_false_reject must be in [0, 1], got {max_false_reject}")
    distinct, group = np.unique(logits, return_inverse=True)
    # Candidate j rejects the logits below distinct[j] (candidate 0: none): the rejected
    # valid / invalid counts are prefix sums over the distinct values.
    candidates = np.concatenate([[distinct[0] - 1.0], (distinct[:-1] + distinct[1:]) / 2])
    per_valid = np.bincount(group, weights=valid, minlength=distinct.size)
    per_invalid = np.bincount(group, weights=~valid, minlength=distinct.size)
    rejected_valid = np.concatenate([[0.0], np.cumsum(per_valid)[:-1]])
    rejected_invalid = np.concatenate([[0.0], np.cumsum(per_invalid)[:-1]])
    n_valid = valid.sum()
    accuracy = (rejected_invalid + n_valid - rejected_valid) / valid.size
    false_reject = rejected_valid / max(n_valid, 1)
    allowed = false_reject <= max_false_reject + 1e-12
    # Accept-all (candidate 0) rejects no valid action, so one is always allowed.
    best = np.flatnonzero(allowed & (accuracy == accuracy[allowed].max()))[0]
    return float(candidates[best])
