"""Variational seq2seq policy (paper App. A, B.3); the employee and the manager share it.

inputs: latents of the task's commands (a masked sequence), the (sub)goal, s_{t-1}, s_t
  -> one sequence [goal, s_{t-1}, s_t, cmd_1 .. cmd_M] (+ a learned type embedding), read
     by a unidirectional LSTM; PAD commands are skipped exactly (the carry does not move)
  -> dropout on the final hidden state -> mu, log sigma (64-d each)
  -> z = mu + sigma * eps (reparameterisation)
  -> LSTM text decoder (state initialised from z) -> action or subgoal tokens.

The commands are fed as a sequence rather than pooled: order-free pooling would be the
alternative, but the paper feeds "latents of commands" to an LSTM, so we keep its reading.
The paper does not say in which order the LSTM reads them. We read the (sub)goal and the
states first: the action is mostly a choice among the commands, and an LSTM that already
knows what it is looking for while it reads them learns that choice far faster than one
that must remember all of them until the goal comes last (measured at the quick preset
while the order was chosen; no result file keeps that comparison).

`context_every_step` (not in the paper; the CPU presets) gives every step of the LSTM the
(sub)goal and the two states beside its own latent, so that it can judge each command as
it reads it instead of carrying the goal through the recurrence (measured at the quick
preset, 32K imitation examples: held-out exact match 0.33 against 0.18, greedy subgoal
success from unsolved Φ0 starts 0.29 against 0.06; adding one projection of the context
instead of concatenating it gave 0.23 / 0.17).

`latent_match_weight` (not in the paper, 0 in the `paper` preset) adds
w * ||mu - y||^2 to the imitation loss, y the frozen autoencoder's latent of the target
text: the decoder starts as the autoencoder's, so a mu near y already decodes to the
target, and the squared error is a dense signal that a small CPU budget learns from.
`Policy` gives pure functions: `sample`, `log_prob`, `greedy`; no state outside the args.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from scope_jax.models.config import PolicyConfig
from scope_jax.models.text import (
    MaskedLSTM,
    TextDecoder,
    autoregressive_decode,
    decoder_targets,
    sequence_log_prob,
    shift_right,
)

TYPE_COMMAND, TYPE_GOAL, TYPE_STATE_PREV, TYPE_STATE = range(4)
LOG_SIGMA_MIN, LOG_SIGMA_MAX = -7.0, 2.0  # keeps exp() finite and the KL bounded
SHARED_TEXT_IO = ("embed", "out")  # decoder submodules that are the autoencoder's


@struct.dataclass
class PolicyInputs:
    commands: jax.Array  # [..., M, d] latents of the task's commands
    command_mask: jax.Array  # [..., M] bool, False for padding
    goal: jax.Array  # [..., d] latent of the (sub)goal
    state_prev: jax.Array  # [..., d] latent of s_{t-1}
    state: jax.Array  # [..., d] latent of s_t

    @classmethod
    def from_batch(cls, batch) -> PolicyInputs:
        return cls(**{f: batch[f] for f in cls.__dataclass_fields__})


class PolicyModule(nn.Module):
    config: PolicyConfig

    def setup(self):
        c = self.config
        self.type_embed = nn.Embed(4, c.latent_dim)
        self.trunk = MaskedLSTM(c.hidden_dim)
        self.trunk_dropout = nn.Dropout(c.dropout)
        self.mu = nn.Dense(c.latent_dim)
        self.log_sigma = nn.Dense(c.latent_dim)
        self.decoder = TextDecoder(
            c.vocab_size, c.embed_dim, c.decoder_hidden_dim, c.latent_every_step
        )

    def posterior(self, inputs: PolicyInputs, train: bool = False):
        singles = jnp.stack([inputs.goal, inputs.state_prev, inputs.state], axis=-2)
        latents = jnp.concatenate([singles, inputs.commands], axis=-2)
        m = inputs.commands.shape[-2]
        types = jnp.array([TYPE_GOAL, TYPE_STATE_PREV, TYPE_STATE] + [TYPE_COMMAND] * m)
        ones = jnp.ones(inputs.command_mask.shape[:-1] + (3,), bool)
        mask = jnp.concatenate([ones, inputs.command_mask.astype(bool)], -1)
        x = latents + self.type_embed(types)
        if self.config.context_every_step:
            context = jnp.broadcast_to(singles.reshape(singles.shape[:-2] + (1, -1)),
                                       x.shape[:-1] + (3 * x.shape[-1],))  # fmt: skip
            x = jnp.concatenate([x, context], -1)
        (_, h), _ = self.trunk(x, mask)
        h = self.trunk_dropout(h, deterministic=not train)
        log_sigma = jnp.clip(self.log_sigma(h), LOG_SIGMA_MIN, LOG_SIGMA_MAX)
        return self.mu(h), log_sigma

    def decode_logits(self, z, targets):
        return self.decoder(z, shift_right(targets))

    def decoder_carry(self, z):
        return self.decoder.initial_carry(z)

    def decode_step(self, carry, token):
        return self.decoder.step(carry, token)

    def __call__(self, inputs: PolicyInputs, targets: jax.Array):
        mu, _ = self.posterior(inputs)
        return self.decode_logits(mu, targets)


# The facade's methods are jitted with the (hashable, frozen) facade static, so eager
# calls compile once per shape; inside an outer jit or vmap they are simply inlined.
_jit_method = functools.partial(jax.jit, static_argnums=0)


@dataclass(frozen=True)
class Policy:
    """Pure functions of the variational policy for one config."""

    config: PolicyConfig

    @property
    def module(self) -> PolicyModule:
        return PolicyModule(self.config)

    def example_inputs(self, batch_shape=(1,)) -> PolicyInputs:
        c = self.config
        z = jnp.zeros(batch_shape + (c.latent_dim,))
        return PolicyInputs(
            commands=jnp.zeros(batch_shape + (c.max_commands, c.latent_dim)),
            command_mask=jnp.ones(batch_shape + (c.max_commands,), bool),
            goal=z,
            state_prev=z,
            state=z,
        )

    @_jit_method
    def init(self, key: jax.Array):
        tokens = jnp.zeros((1, self.config.max_len), jnp.int32)
        return self.module.init(key, self.example_inputs(), tokens)["params"]

    @_jit_method
    def posterior(self, params, inputs: PolicyInputs, dropout_key: jax.Array | None = None):
        """(mu, log_sigma) [..., d]; dropout is on when a key is given (training)."""
        variables = {"params": params}
        if dropout_key is None:
            return self.module.apply(variables, inputs, method=PolicyModule.posterior)
        return self.module.apply(
            variables, inputs, True, method=PolicyModule.posterior, rngs={"dropout": dropout_key}
        )

    @_jit_method
    def _decode(self, params, z, key):
        module, variables = self.module, {"params": params}
        carry = module.apply(variables, z, method=PolicyModule.decoder_carry)

        def step(carry, token):
            return module.apply(variables, carry, token, method=PolicyModule.decode_step)

        return autoregressive_decode(step, carry, self.config.max_len, key, self.config.temperature)

    @_jit_method
    def sample(self, params, key: jax.Array, inputs: PolicyInputs) -> jax.Array:
        """Tokens [..., max_len]: z ~ q(z | inputs), then tokens sampled at `temperature`."""
        z_key, token_key = jax.random.split(key)
        mu, log_sigma = self.posterior(params, inputs)
        z = mu + jnp.exp(log_sigma) * jax.random.normal(z_key, mu.shape)
        return self._decode(params, z, token_key)

    @_jit_method
    def greedy(self, params, inputs: PolicyInputs) -> jax.Array:
        """Tokens [..., max_len]: z = mu and argmax tokens (the evaluation policy)."""
        mu, _ = self.posterior(params, inputs)
        return self._decode(params, mu, None)

    @_jit_method
    def log_prob(
        self, params, key: jax.Array | None, inputs: PolicyInputs, tokens: jax.Array
    ) -> jax.Array:
        """log pi(tokens | inputs) [...] with one reparameterised z drawn with `key`
        (z = mu when key is None); the target includes the EOS after the content."""
        return self.forward(params, key, inputs, tokens)["log_prob"]

    @functools.partial(jax.jit, static_argnums=(0, 5))
    def forward(self, params, key, inputs, tokens, train: bool = False):
        """Everything a loss needs: log_prob, KL to N(0, I), token accuracy, per example.
        With `train`, `key` also drives the trunk's dropout."""
        targets, mask = decoder_targets(tokens)
        if key is None:
            if train:
                raise ValueError("training needs a key for z and dropout")
            mu, log_sigma = self.posterior(params, inputs)
            z = mu
        else:
            z_key, dropout_key = jax.random.split(key)
            mu, log_sigma = self.posterior(params, inputs, dropout_key if train else None)
            z = mu + jnp.exp(log_sigma) * jax.random.normal(z_key, mu.shape)
        logits = self.module.apply(
            {"params": params}, z, targets, method=PolicyModule.decode_logits
        )
        kl = 0.5 * jnp.sum(jnp.exp(2 * log_sigma) + mu**2 - 1.0 - 2 * log_sigma, -1)
        correct = (jnp.argmax(logits, -1) == targets) & mask
        return {
            "log_prob": sequence_log_prob(logits, targets, mask),
            "kl": kl,
            "token_correct": correct.sum(-1),
            "token_count": mask.sum(-1),
            "exact_match": jnp.all((jnp.argmax(logits, -1) == targets) | ~mask, -1),
            "sigma": jnp.mean(jnp.exp(log_sigma), -1),
            "mu": mu,
        }

    @_jit_method
    def weighted_loss(self, params, key, inputs, tokens, weight, target_latent=None):
        """Weighted NLL (+ kl_weight * KL, + latent_match_weight * ||mu - target_latent||^2
        when a target latent is given), normalised by the total weight, so imitation (all
        weights 1) is the plain mean and CEM's 1/|trajectory| weights are relative."""
        out = self.forward(params, key, inputs, tokens, train=True)
        weight = weight.astype(jnp.float32)
        total = jnp.maximum(weight.sum(), 1e-8)
        nll = -jnp.sum(weight * out["log_prob"]) / total
        kl = jnp.sum(weight * out["kl"]) / total
        loss = nll + self.config.kl_weight * kl
        if target_latent is not None and self.config.latent_match_weight > 0:
            sq = jnp.sum((out["mu"] - jax.lax.stop_gradient(target_latent)) ** 2, -1)
            latent_mse = jnp.sum(weight * sq) / total
            loss = loss + self.config.latent_match_weight * latent_mse
        else:
            latent_mse = jnp.float32(0.0)
        metrics = {
            "loss": loss,
            "nll": nll,
            "kl": kl,
            "latent_mse": latent_mse,
            "token_accuracy": out["token_correct"].sum() / jnp.maximum(out["token_count"].sum(), 1),
            "exact_match": jnp.mean(out["exact_match"]),
            "sigma": jnp.mean(out["sigma"]),
        }
        return loss, metrics


def is_shared_text_io(path: tuple[str, ...]) -> bool:
    """True for the params of the decoder's token embedding and output projection."""
    return len(path) >= 2 and path[0] == "decoder" and path[1] in SHARED_TEXT_IO


def init_decoder_from_autoencoder(policy_params, autoencoder_params, policy_config, ae_config):
    """Policy params whose text decoder is a copy of the autoencoder's, as the paper
    initialises it: the action latent y lives in the space the autoencoder decodes."""
    pairs = (
        ("vocab_size", "vocab_size"),
        ("embed_dim", "embed_dim"),
        ("decoder_hidden_dim", "hidden_dim"),
        ("latent_dim", "latent_dim"),
        ("latent_every_step", "latent_every_step"),
    )
    for policy_field, ae_field in pairs:
        mine, theirs = getattr(policy_config, policy_field), getattr(ae_config, ae_field)
        if mine != theirs:
            raise ValueError(
                f"policy {policy_field}={mine} does not match the autoencoder's "
                f"{ae_field}={theirs}; the decoder cannot be copied"
            )
    copied = jax.tree.map(jnp.array, autoencoder_params["decoder"])
    jax.tree.map(_check_same_shape, policy_params["decoder"], copied)
    return {**policy_params, "decoder": copied}


def _check_same_shape(a, b):
    if a.shape != b.shape:
        raise ValueError(f"decoder parameter shape {a.shape} != autoencoder's {b.shape}")
