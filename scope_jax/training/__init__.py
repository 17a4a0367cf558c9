"""Jitted optax train steps, epoch loops and orbax checkpoints."""

from scope_jax.training.checkpoint import (
    CheckpointMismatchError,
    latest_checkpoint_step,
    read_checkpoint_meta,
    restore_checkpoint,
    save_checkpoint,
)
from scope_jax.training.loops import epoch_batches, evaluate, fit
from scope_jax.training.steps import ModelTraining, make_train_step, make_training
from scope_jax.training.synthetic import benchmark_setup, synthetic_batch
from scope_jax.training.train_state import TrainState, create_train_state

__all__ = [
    "CheckpointMismatchError",
    "ModelTraining",
    "TrainState",
    "benchmark_setup",
    "create_train_state",
    "epoch_batches",
    "evaluate",
    "fit",
    "latest_checkpoint_step",
    "make_train_step",
    "make_training",
    "read_checkpoint_meta",
    "restore_checkpoint",
    "save_checkpoint",
    "synthetic_batch",
]
