"""LSTM autoencoder (paper App. B.1): texts -> 64-d latents -> texts.

tokens --embed--> LSTM encoder (final state at the last non-PAD token) --linear--> latent
latent --tanh(linear)--> decoder (c, h) --teacher-forced LSTM over the embedded inputs--> logits

The encoder and the decoder share one token embedding. `Autoencoder` is the functional face
used everywhere else: pure functions of (params, arrays), safe under jit and vmap.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp

from scope_jax.models.config import AutoencoderConfig
from scope_jax.models.text import (
    MaskedLSTM,
    TextDecoder,
    autoregressive_decode,
    content_mask,
    decoder_targets,
    shift_right,
)


class AutoencoderModule(nn.Module):
    config: AutoencoderConfig

    def setup(self):
        c = self.config
        self.decoder = TextDecoder(c.vocab_size, c.embed_dim, c.hidden_dim, c.latent_every_step)
        self.encoder_lstm = MaskedLSTM(c.hidden_dim)
        self.to_latent = nn.Dense(c.latent_dim)

    def encode(self, tokens: jax.Array) -> jax.Array:
        # The masked LSTM skips PAD wherever it is, so its final h is the state after the
        # last content token it reads, whatever the length.
        if self.config.reverse_input:
            tokens = tokens[..., ::-1]
        (_, h), _ = self.encoder_lstm(self.decoder.embed(tokens), content_mask(tokens))
        return self.to_latent(h)

    def decode_logits(self, latent: jax.Array, targets: jax.Array) -> jax.Array:
        return self.decoder(latent, shift_right(targets))

    def decode_step(self, carry, token):
        return self.decoder.step(carry, token)

    def decoder_carry(self, latent: jax.Array):
        return self.decoder.initial_carry(latent)

    def __call__(self, tokens: jax.Array) -> jax.Array:
        targets, _ = decoder_targets(tokens)
        return self.decode_logits(self.encode(tokens), targets)


# The facade's methods are jitted with the (hashable, frozen) facade static, so eager
# calls compile once per shape; inside an outer jit or vmap they are simply inlined.
_jit_method = functools.partial(jax.jit, static_argnums=0)


@dataclass(frozen=True)
class Autoencoder:
    """Pure functions of the autoencoder for one config (hashable: usable as a jit static)."""

    config: AutoencoderConfig

    @property
    def module(self) -> AutoencoderModule:
        return AutoencoderModule(self.config)

    @_jit_method
    def init(self, key: jax.Array):
        tokens = jnp.zeros((1, self.config.max_len), jnp.int32)
        return self.module.init(key, tokens)["params"]

    @_jit_method
    def encode(self, params, tokens: jax.Array) -> jax.Array:
        """Latents [..., latent_dim] of token arrays [..., L]."""
        return self.module.apply({"params": params}, tokens, method=AutoencoderModule.encode)

    @_jit_method
    def logits(self, params, tokens: jax.Array) -> jax.Array:
        """Teacher-forced reconstruction logits [..., L, V]."""
        return self.module.apply({"params": params}, tokens)

    @functools.partial(jax.jit, static_argnums=(0, 3))
    def greedy_decode(self, params, latent: jax.Array, max_len: int | None = None) -> jax.Array:
        """Greedy text [..., max_len] of latents [..., latent_dim] (EOS kept, PAD after)."""
        module = self.module
        variables = {"params": params}
        carry = module.apply(variables, latent, method=AutoencoderModule.decoder_carry)

        def step(carry, token):
            return module.apply(variables, carry, token, method=AutoencoderModule.decode_step)

        return autoregressive_decode(step, carry, max_len or self.config.max_len)

    @_jit_method
    def reconstruct(self, params, tokens: jax.Array) -> jax.Array:
        """encode then greedy-decode, at the width of the input."""
        return self.greedy_decode(params, self.encode(params, tokens), tokens.shape[-1])

    @_jit_method
    def loss(self, params, tokens: jax.Array):
        """Mean token cross-entropy over content+EOS positions, and metrics."""
        targets, mask = decoder_targets(tokens)
        logits = self.logits(params, tokens)
        return reconstruction_loss(logits, targets, mask)


def reconstruction_loss(logits, targets, mask):
    """Token cross-entropy averaged over the masked positions; token accuracy and the
    exact-match rate of the teacher-forced argmax (every masked position right)."""
    logp = jax.nn.log_softmax(logits, -1)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    n_tokens = jnp.maximum(mask.sum(), 1)
    loss = jnp.sum(jnp.where(mask, nll, 0.0)) / n_tokens
    correct = (jnp.argmax(logits, -1) == targets) | ~mask
    metrics = {
        "loss": loss,
        "token_accuracy": jnp.sum(correct & mask) / n_tokens,
        "exact_match": jnp.mean(jnp.all(correct, -1)),
    }
    return loss, metrics


def exact_match(predicted: jax.Array, tokens: jax.Array) -> jax.Array:
    """Per-text [...] bool: a decoded text equals the target text (content and EOS)."""
    targets, mask = decoder_targets(tokens)
    return jnp.all((predicted == targets) | ~mask, -1)
