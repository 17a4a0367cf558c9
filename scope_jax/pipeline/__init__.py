"""The training pipeline: stage functions (autoencoder, latent cache, EWM, employee
imitation) with resumable checkpoints and measured metrics (`stages`, `metrics`)."""

from scope_jax.pipeline.stages import (
    BUDGETS,
    STAGES,
    Budget,
    StageMismatchError,
    StageResult,
    cache_latents,
    pipeline_config,
    run_stages,
    train_autoencoder,
    train_employee,
    train_ewm,
)

__all__ = [
    "BUDGETS",
    "STAGES",
    "Budget",
    "StageMismatchError",
    "StageResult",
    "cache_latents",
    "pipeline_config",
    "run_stages",
    "train_autoencoder",
    "train_employee",
    "train_ewm",
]
