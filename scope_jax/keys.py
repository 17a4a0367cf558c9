"""Every random key and seed of the pipeline, derived from (run seed, stage, purpose).

    seed_for(seed, "ewm", TRAIN)          -> int: the EWM's data order, init and dropout
    key_for(seed, "evaluation", MEASURE)  -> key: the evaluation's rollouts

Callers name what a key is for; none computes an offset.
"""

from __future__ import annotations

import jax

# Purposes.
TRAIN = "train"  # a stage's own training: data order, initialisation, dropout, CEM starts
MEASURE = "measure"  # the rollouts a stage measures its held-out figures with
HELDOUT = "heldout"  # which held-out rows / starts / games a figure is measured on
CEM_ITERATIONS = "cem_iterations"  # the base key of CEM iteration i (fold_in(base, i))
RANDOM_ACTIONS = "random_actions"  # the latent cache's one random action per Φ row

# The order of the stage list before keys were named: the numbering this module still
# reproduces, so that the move to named stages changed no figure.
_ORDER = ("autoencoder", "latents", "ewm", "employee", "employee_cem", "manager",
          "manager_cem", "evaluation")  # fmt: skip


def seed_for(seed: int, stage: str, purpose: str) -> int:
    """An integer seed (for `training.fit` and `jax.random.key`)."""
    if purpose == TRAIN:
        return int(seed) * len(_ORDER) + _ORDER.index(stage)
    if purpose == HELDOUT:
        return int(seed)
    raise ValueError(f"no integer seed for purpose {purpose!r}")


def key_for(seed: int, stage: str, purpose: str) -> jax.Array:
    """A PRNG key."""
    if purpose == MEASURE:
        return jax.random.fold_in(jax.random.key(int(seed)), 100 + _ORDER.index(stage))
    if purpose == RANDOM_ACTIONS:
        return jax.random.fold_in(jax.random.key(int(seed)), _ORDER.index(stage))
    if purpose == CEM_ITERATIONS:
        return jax.random.fold_in(jax.random.key(seed_for(seed, stage, TRAIN)), 7919)
    return jax.random.key(seed_for(seed, stage, purpose))
