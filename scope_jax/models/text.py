"""Building blocks shared by the autoencoder and the policies: a masked LSTM, the LSTM text
decoder, teacher-forcing targets and the autoregressive decode loop.

Every module works on any number of leading batch dimensions (including none), so the
functional wrappers built on them can be vmapped freely.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from scope_jax.models.config import BOS, EOS, PAD

Carry = tuple[jax.Array, jax.Array]  # (c, h), flax's LSTMCell layout


class MaskedLSTM(nn.Module):
    """LSTM over inputs [..., T, F] with a mask [..., T]; returns (final carry, outputs).

    Where the mask is False the carry does not move, so padding anywhere in the sequence
    (not only at its end) is skipped exactly and the final carry is the one after the last
    real input. The input projection of every step is one matmul before the scan; only the
    recurrent matmul is sequential (the bulk of the speed on a CPU). Parameters: input
    kernel [F, 4H], recurrent kernel [H, 4H], bias [4H] -- the same count as flax's
    LSTMCell; gate order i, f, g, o.
    """

    features: int

    @nn.compact
    def __call__(self, inputs, mask, initial_carry: Carry | None = None):
        h_dim = self.features
        w_in = self.param(
            "input_kernel", nn.initializers.lecun_normal(), (inputs.shape[-1], 4 * h_dim)
        )
        w_rec = self.param("recurrent_kernel", _orthogonal_per_gate, (h_dim, 4 * h_dim))
        # Forget-gate bias 1: remembering is the default at init (Jozefowicz et al., 2015).
        bias = self.param("bias", _forget_bias_one, (4 * h_dim,))
        if initial_carry is None:
            zeros = jnp.zeros(inputs.shape[:-2] + (h_dim,), inputs.dtype)
            initial_carry = (zeros, zeros)
        projected = inputs @ w_in + bias  # [..., T, 4H]

        def step(carry, xs):
            x, keep = xs
            c, h = carry
            i, f, g, o = jnp.split(x + h @ w_rec, 4, axis=-1)
            new_c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            new_h = jax.nn.sigmoid(o) * jnp.tanh(new_c)
            keep = keep[..., None]
            carry = (jnp.where(keep, new_c, c), jnp.where(keep, new_h, h))
            return carry, carry[1]

        # Time-major inside the scan so any number of batch dims works.
        xs = (jnp.moveaxis(projected, -2, 0), jnp.moveaxis(mask.astype(bool), -1, 0))
        carry, outputs = jax.lax.scan(step, initial_carry, xs)
        return carry, jnp.moveaxis(outputs, 0, -2)


def _orthogonal_per_gate(key, shape, dtype=jnp.float32):
    keys = jax.random.split(key, 4)
    gate = nn.initializers.orthogonal()
    return jnp.concatenate([gate(k, (shape[0], shape[0]), dtype) for k in keys], axis=-1)


def _forget_bias_one(key, shape, dtype=jnp.float32):
    del key
    h_dim = shape[0] // 4
    return jnp.zeros(shape, dtype).at[h_dim : 2 * h_dim].set(1.0)


def content_mask(tokens: jax.Array) -> jax.Array:
    return tokens != PAD


def decoder_targets(tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Targets and loss mask for teacher forcing.

    The decoder must learn where a text stops, so an EOS is placed right after the content
    when the array has room and none is there yet. The loss covers the content and that EOS.
    """
    length = tokens.shape[-1]
    n = content_mask(tokens).sum(-1, keepdims=True)
    has_eos = (tokens == EOS).any(-1, keepdims=True)
    at_end = jnp.arange(length) == n
    targets = jnp.where(at_end & ~has_eos, EOS, tokens).astype(jnp.int32)
    return targets, targets != PAD


def shift_right(targets: jax.Array) -> jax.Array:
    """Decoder inputs for teacher forcing: BOS then the targets shifted by one."""
    bos = jnp.full(targets.shape[:-1] + (1,), BOS, targets.dtype)
    return jnp.concatenate([bos, targets[..., :-1]], axis=-1)


class TextDecoder(nn.Module):
    """LSTM decoder whose initial state is a function of a latent vector.

    `embed` and `out` are the token embedding and output projection; the policy freezes
    them when they are the autoencoder's (`PolicyConfig.share_text_io`).
    """

    vocab_size: int
    embed_dim: int
    hidden_dim: int
    # Feed the latent beside each token embedding (not only into the initial state), so
    # the decoder need not carry it through the recurrence.
    latent_every_step: bool = False

    def setup(self):
        self.embed = nn.Embed(self.vocab_size, self.embed_dim)
        self.init_c = nn.Dense(self.hidden_dim)
        self.init_h = nn.Dense(self.hidden_dim)
        self.lstm = MaskedLSTM(self.hidden_dim)
        self.out = nn.Dense(self.vocab_size)

    def initial_carry(self, latent: jax.Array):
        carry = (jnp.tanh(self.init_c(latent)), jnp.tanh(self.init_h(latent)))
        # With `latent_every_step` the latent rides along in the carry of the decode loop.
        return (*carry, latent) if self.latent_every_step else carry

    def _inputs(self, embedded, latent):
        if not self.latent_every_step:
            return embedded
        latent = jnp.broadcast_to(latent[..., None, :],
                                  embedded.shape[:-1] + latent.shape[-1:])  # fmt: skip
        return jnp.concatenate([embedded, latent], -1)

    def __call__(self, latent: jax.Array, inputs: jax.Array) -> jax.Array:
        """Teacher-forced logits [..., L, V] for decoder inputs [..., L] (see shift_right)."""
        carry = self.initial_carry(latent)[:2]
        mask = jnp.ones(inputs.shape, bool)
        _, hidden = self.lstm(self._inputs(self.embed(inputs), latent), mask, carry)
        return self.out(hidden)

    def step(self, carry, token: jax.Array):
        """One autoregressive step: previous token [...] -> (carry, logits [..., V])."""
        latent = carry[2] if self.latent_every_step else None
        x = self._inputs(self.embed(token)[..., None, :], latent)
        mask = jnp.ones(token.shape + (1,), bool)
        lstm_carry, hidden = self.lstm(x, mask, carry[:2])
        new_carry = (*lstm_carry, latent) if self.latent_every_step else lstm_carry
        return new_carry, self.out(hidden[..., 0, :])


def autoregressive_decode(
    step: Callable[[Carry, jax.Array], tuple[Carry, jax.Array]],
    carry: Carry,
    max_len: int,
    key: jax.Array | None = None,
    temperature: float = 1.0,
) -> jax.Array:
    """Tokens [..., max_len]: greedy when `key` is None, else sampled at `temperature`.

    The EOS is kept in the output and everything after it is PAD, so the output has the
    same layout as the texts the models are trained on.
    """
    batch_shape = carry[1].shape[:-1]
    keys = jax.random.split(key, max_len) if key is not None else jnp.arange(max_len)

    def body(state, step_key):
        carry, previous, done = state
        carry, logits = step(carry, previous)
        if key is None:
            token = jnp.argmax(logits, -1)
        else:
            token = jax.random.categorical(step_key, logits / temperature, axis=-1)
        token = jnp.where(done, PAD, token).astype(jnp.int32)
        return (carry, token, done | (token == EOS)), token

    start = (carry, jnp.full(batch_shape, BOS, jnp.int32), jnp.zeros(batch_shape, bool))
    _, tokens = jax.lax.scan(body, start, keys)
    return jnp.moveaxis(tokens, 0, -1)


def sequence_log_prob(logits: jax.Array, targets: jax.Array, mask: jax.Array) -> jax.Array:
    """Sum over the masked positions of log p(target token): [..., L, V] -> [...]."""
    logp = jax.nn.log_softmax(logits, -1)
    picked = jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    return jnp.sum(jnp.where(mask, picked, 0.0), -1)
