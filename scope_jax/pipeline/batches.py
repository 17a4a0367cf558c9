"""Batches of cached latents, and the small array helpers every stage shares.

The autoencoder is frozen after its stage, so every text's latent is a constant: the latent
cache stores each distinct text once and Φ as integer ids into that table.  `Gather` and
`Commands` are lazy arrays over those ids, so `training.fit` and `training.evaluate` gather
latents per batch and never run the encoder.

The command axis of a batch is as wide as the batch needs (a few width buckets,
`COMMAND_WIDTHS`), not `max_commands`: padding commands are masked out exactly (the
policy's LSTM carry does not move; the EWM's attention gives them zero weight), and no
parameter's shape depends on the width (measured: 133 EWM examples/s at the cpu preset
against ~63 at the full 80).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from scope_jax.errors import ConfigError

COMMAND_WIDTHS = (16, 32, 48)  # then max_commands


def command_width(n: int, max_commands: int, widths: Sequence[int] | None = None) -> int:
    """The narrowest bucket of `widths` (default `COMMAND_WIDTHS`, then `max_commands`)
    holding n commands."""
    for width in COMMAND_WIDTHS if widths is None else widths:
        if n <= width <= max_commands:
            return width
    if n > max_commands:
        raise ConfigError(f"a task lists {n} commands, more than max_commands = {max_commands}")
    return max_commands


class Gather:
    """A lazy [N, ...] array: rows `table[ids[index]]` (ids -1: zeros). `fit` and
    `evaluate` index it like an array, so latents are gathered per batch only."""

    def __init__(self, table: np.ndarray, ids: np.ndarray):
        self.table, self.ids = table, ids

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, index):
        ids = self.ids[index]
        return np.where((ids >= 0)[..., None], self.table[np.maximum(ids, 0)], 0.0)


class Commands:
    """Lazy (latents [N, W, d], mask [N, W]) of command-id rows, W bucketed per batch."""

    def __init__(self, table: np.ndarray, ids: np.ndarray, max_commands: int, mask=False):
        self.table, self.ids, self.max_commands, self.mask = table, ids, max_commands, mask

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, index):
        ids = self.ids[index]
        width = command_width(int((ids >= 0).sum(-1).max(initial=0)), self.max_commands)
        ids = ids[..., :width]
        if self.mask:
            return ids >= 0
        return np.where((ids >= 0)[..., None], self.table[np.maximum(ids, 0)], 0.0)


def command_rows(table, ids, max_commands):
    return {
        "commands": Commands(table, ids, max_commands),
        "command_mask": Commands(table, ids, max_commands, mask=True),
    }


def subset(n: int, size: int, seed: int) -> np.ndarray:
    if size >= n:
        return np.arange(n)
    key = jax.random.key(seed)
    return np.sort(np.asarray(jax.random.permutation(key, n))[:size])


def select(data: dict, index: np.ndarray) -> dict:
    out = {}
    for k, v in data.items():
        if isinstance(v, Gather):
            out[k] = Gather(v.table, v.ids[index])
        elif isinstance(v, Commands):
            out[k] = Commands(v.table, v.ids[index], v.max_commands, v.mask)
        else:
            out[k] = np.asarray(v)[index]
    return out


# ---------------------------------------------------------------------------------------
# Stage 1: the autoencoder
# ---------------------------------------------------------------------------------------


def fit_to(tokens: np.ndarray, length: int) -> np.ndarray:
    out = np.zeros((tokens.shape[0], length), np.int32)
    width = min(length, tokens.shape[1])
    out[:, :width] = tokens[:, :width]
    return out


def length_stats(tokens: np.ndarray, max_len: int) -> dict:
    """Content lengths of a corpus and how many texts `max_len` cuts (content + EOS)."""
    lengths = (np.asarray(tokens) != 0).sum(1)
    return {
        "max": int(lengths.max(initial=0)),
        "p50": float(np.percentile(lengths, 50)) if lengths.size else 0.0,
        "p99": float(np.percentile(lengths, 99)) if lengths.size else 0.0,
        "p999": float(np.percentile(lengths, 99.9)) if lengths.size else 0.0,
        "max_len": max_len,
        "cut_share": float((lengths > max_len - 1).mean()) if lengths.size else 0.0,
    }


def rate(history, batch_size, seconds):
    if not history or seconds <= 0:
        return None
    return history[-1]["step"] * batch_size / seconds


def batched(fn, x: np.ndarray, batch: int) -> np.ndarray:
    """fn over fixed-size batches (the last padded with its first row): one compile."""
    outs = []
    for start in range(0, x.shape[0], batch):
        part = x[start : start + batch]
        n = part.shape[0]
        if n < batch:
            part = np.concatenate([part, np.repeat(part[:1], batch - n, 0)])
        outs.append(np.asarray(fn(part))[:n])
    return np.concatenate(outs) if outs else np.zeros((0,), np.float32)


# ---------------------------------------------------------------------------------------
# Stage 2: the latent cache
# ---------------------------------------------------------------------------------------


def batched_tree(fn, args, n: int, batch: int):
    """fn over fixed-size row batches of a tuple of arrays; outputs concatenated."""
    outs = []
    for start in range(0, n, batch):
        part = [np.asarray(a)[start : start + batch] for a in args]
        m = part[0].shape[0]
        if m < batch:
            part = [np.concatenate([p, np.repeat(p[:1], batch - m, 0)]) for p in part]
        outs.append([np.asarray(o)[:m] for o in fn(*part)])
    return [np.concatenate(o) for o in zip(*outs, strict=True)]
