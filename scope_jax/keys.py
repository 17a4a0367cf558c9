"""Every random key and seed of the pipeline, derived by name from (run seed, stage, purpose).

    seed_for(seed, "ewm", TRAIN)          -> int: the EWM's data order, init and dropout
    key_for(seed, "evaluation", MEASURE)  -> key: the evaluation's rollouts

The integer is the first 31 bits of a BLAKE2b hash of "seed/stage/purpose", so a key
depends only on those three names: adding, removing or reordering stages changes no other
stage's randomness, and two purposes of one stage never share a key.  Callers name what a
key is for; none computes an offset.
"""

from __future__ import annotations

import hashlib

import jax

# Purposes.
TRAIN = "train"  # a stage's own training: data order, initialisation, dropout, CEM starts
MEASURE = "measure"  # the rollouts a stage measures its held-out figures with
HELDOUT = "heldout"  # which held-out rows / starts / games a figure is measured on
CEM_ITERATIONS = "cem_iterations"  # the base key of CEM iteration i (fold_in(base, i))
RANDOM_ACTIONS = "random_actions"  # the latent cache's one random action per Φ row


def seed_for(seed: int, stage: str, purpose: str) -> int:
    """An integer seed in [0, 2**31) (for `training.fit` and `jax.random.key`)."""
    text = f"{int(seed)}/{stage}/{purpose}".encode()
    digest = hashlib.blake2b(text, digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


def key_for(seed: int, stage: str, purpose: str) -> jax.Array:
    """A PRNG key."""
    return jax.random.key(seed_for(seed, stage, purpose))
