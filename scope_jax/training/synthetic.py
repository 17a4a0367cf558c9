"""Synthetic batches of the right shapes for every model, and what a throughput benchmark
needs (`benchmark_setup`): tests and `benchmarks/train_throughput.py` use these without the
data pipeline. The numbers are random; only shapes, dtypes and masks are realistic.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from scope_jax.models.config import UNK, preset
from scope_jax.training.steps import ModelTraining, make_training
from scope_jax.training.train_state import TrainState

MODELS = ("autoencoder", "ewm", "employee", "manager")


def random_texts(
    rng: np.random.Generator, n: int, max_len: int, vocab_size: int, min_len: int = 1
) -> np.ndarray:
    """[n, max_len] int32 token arrays: content of length in [min_len, max_len - 1] (room for
    EOS) drawn from the non-special ids, PAD after it."""
    lengths = rng.integers(min_len, max_len, size=(n, 1))
    tokens = rng.integers(UNK + 1, vocab_size, size=(n, max_len))
    return np.where(np.arange(max_len) < lengths, tokens, 0).astype(np.int32)


def _task_latents(rng: np.random.Generator, n: int, max_commands: int, latent_dim: int) -> dict:
    n_commands = rng.integers(1, max_commands + 1, size=(n, 1))
    return {
        "commands": rng.standard_normal((n, max_commands, latent_dim), np.float32),
        "command_mask": np.arange(max_commands) < n_commands,
        "state_prev": rng.standard_normal((n, latent_dim), np.float32),
        "state": rng.standard_normal((n, latent_dim), np.float32),
    }


def synthetic_batch(model: str, config, seed: int = 0, batch_size: int | None = None) -> dict:
    """A random batch (numpy arrays, as the loops feed them) for `model` in ("autoencoder",
    "ewm", "employee", "manager"), `config` being that model's config. Host-side numpy
    randomness from `seed`: test data should not cost a compilation per shape."""
    rng = np.random.default_rng(seed)
    batch_size = batch_size or config.batch_size
    if model == "autoencoder":
        return {"tokens": random_texts(rng, batch_size, config.max_len, config.vocab_size)}
    if model == "ewm":
        batch = _task_latents(rng, batch_size, config.max_commands, config.latent_dim)
        batch["action"] = rng.standard_normal((batch_size, config.latent_dim), np.float32)
        batch["valid"] = rng.random(batch_size) < 0.5
        return batch
    if model in ("employee", "manager"):
        batch = _task_latents(rng, batch_size, config.max_commands, config.latent_dim)
        batch["goal"] = rng.standard_normal((batch_size, config.latent_dim), np.float32)
        batch["tokens"] = random_texts(rng, batch_size, config.max_len, config.vocab_size)
        batch["weight"] = np.ones(batch_size, np.float32)
        return batch
    raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}")


class BenchmarkSetup(NamedTuple):
    training: ModelTraining  # .train_step is the jitted (state, batch, key) -> (state, metrics)
    state: TrainState
    batch: dict
    key: jax.Array
    batch_size: int


def benchmark_setup(
    model: str,
    preset_name: str,
    vocab_size: int,
    batch_size: int | None = None,
    seed: int = 0,
    steps_per_epoch: int = 1000,
) -> BenchmarkSetup:
    """Everything needed to time one model's train step on a preset: time
    `setup.training.train_step(setup.state, setup.batch, setup.key)` (after a warm-up call,
    with `jax.block_until_ready`), examples/s = batch_size / seconds per step."""
    configs = preset(preset_name, vocab_size)
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}")
    config = getattr(configs, model)
    training = make_training(config, steps_per_epoch)
    init_key, step_key = jax.random.split(jax.random.key(seed))
    batch_size = batch_size or config.batch_size
    batch = synthetic_batch(model, config, seed, batch_size)
    return BenchmarkSetup(training, training.init(init_key), batch, step_key, batch_size)
