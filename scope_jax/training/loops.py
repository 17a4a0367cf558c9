"""Epoch loops: shuffled batches, a tqdm bar, JSON-lines metrics, orbax checkpoints, and
exact resumption.

Why a resumed run is bit-identical to an uninterrupted one: everything a step consumes is
a pure function of (seed, step) -- the epoch's permutation is
`jax.random.permutation(fold_in(key(seed), epoch))`, the step's PRNG key is
`fold_in(key(seed), step)` (in separate domains) -- and the checkpoint holds the whole
TrainState plus the running sums of the current epoch's metrics. The last partial batch of
an epoch is dropped so every step has the same shapes (one compilation).

Ctrl-C / SIGTERM (under `interrupts.handling`) stop the loop between two steps, never inside
one: with a run folder the state reached is checkpointed first, so `--resume` loses nothing.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from scope_jax import interrupts, parallel
from scope_jax.training.checkpoint import (
    CheckpointMismatchError,
    latest_checkpoint_step,
    restore_checkpoint,
    save_checkpoint,
)
from scope_jax.training.steps import ModelTraining
from scope_jax.training.train_state import TrainState

# Separate fold_in domains so data order, init and step keys never share randomness.
_DATA, _INIT, _STEP = 0, 1, 2
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"


def num_examples(data: Mapping[str, Any]) -> int:
    if not data:
        raise ValueError("the dataset has no arrays")
    sizes = {k: len(v) for k, v in data.items()}
    n = next(iter(sizes.values()))
    bad = [f"{k} has {s}" for k, s in sizes.items() if s != n]
    if bad:
        raise ValueError(f"dataset arrays differ in length (expected {n}): {', '.join(bad)}")
    return n


def epoch_batches(seed: int, epoch: int, n: int, batch_size: int) -> np.ndarray:
    """[steps_per_epoch, batch_size] example indices of an epoch: a pure fn of (seed, epoch)."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), _DATA), epoch)
    order = np.asarray(jax.random.permutation(key, n))
    steps = n // batch_size
    return order[: steps * batch_size].reshape(steps, batch_size)


def init_key(seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), _INIT)


def step_key(seed: int, step: int) -> jax.Array:
    return jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), _STEP), step)


def evaluate(
    training: ModelTraining, params, data: Mapping[str, Any], batch_size: int | None = None
) -> dict[str, float]:
    """Metrics over a whole dataset, in order (the last, smaller batch included)."""
    n = num_examples(data)
    batch_size = batch_size or training.config.batch_size
    numerators: dict[str, float] = {}
    denominators: dict[str, float] = {}
    for start in range(0, n, batch_size):
        batch = {k: np.asarray(v[start : start + batch_size]) for k, v in data.items()}
        for name, (num, den) in jax.device_get(training.eval_step(params, batch)).items():
            numerators[name] = numerators.get(name, 0.0) + float(num)
            denominators[name] = denominators.get(name, 0.0) + float(den)
    return {
        k: numerators[k] / denominators[k] if denominators[k] else float("nan") for k in numerators
    }


def _append_jsonl(path: str, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _drop_records_after(path: str, step: int) -> None:
    """Forget lines logged after the checkpoint we resume from (they will be logged again)."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = [line for line in f if line.strip() and json.loads(line)["step"] <= step]
    with open(path, "w") as f:
        f.writelines(lines)


def fit(
    training: ModelTraining,
    data: Mapping[str, Any],
    *,
    epochs: int,
    seed: int,
    batch_size: int | None = None,
    state: TrainState | None = None,
    run_dir: str | os.PathLike | None = None,
    vocabulary: Sequence[str] | None = None,
    checkpoint_every: int | None = None,
    eval_data: Mapping[str, Any] | None = None,
    progress: bool = True,
    on_step: Callable[[int, dict], None] | None = None,
) -> tuple[TrainState, list[dict]]:
    """Train for `epochs` epochs; returns (final state, per-epoch records).

    With `run_dir`, metrics go to `<run_dir>/metrics.jsonl` and checkpoints to
    `<run_dir>/checkpoints` (every epoch end and every `checkpoint_every` steps), and a run
    that finds a checkpoint there resumes from it exactly (the checkpoint must match the
    config and `vocabulary`, and the seed and batch size). `state` is the start when there
    is no checkpoint (default: `training.init` from the seed). `on_step(step, metrics)` is
    called after every step.
    """
    n = num_examples(data)
    batch_size = batch_size or training.config.batch_size
    steps_per_epoch = n // batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"{n} examples are fewer than one batch of {batch_size}")
    total_steps = epochs * steps_per_epoch
    loop_identity = {"seed": seed, "batch_size": batch_size}
    if state is None:
        state = training.init(init_key(seed))

    metrics_path = checkpoint_dir = None
    sums: dict[str, float] = {}
    count = 0
    if run_dir is not None:
        if vocabulary is None:
            raise ValueError("a run_dir needs the vocabulary to record in its checkpoints")
        os.makedirs(run_dir, exist_ok=True)
        metrics_path = os.path.join(run_dir, METRICS_FILE)
        checkpoint_dir = os.path.join(run_dir, CHECKPOINT_DIR)
        resume_step = latest_checkpoint_step(checkpoint_dir)
        if resume_step is not None:
            state, extra = restore_checkpoint(
                checkpoint_dir, state, config=training.config, vocabulary=vocabulary
            )
            if extra.get("loop") != loop_identity:
                raise CheckpointMismatchError(
                    f"checkpoint in {checkpoint_dir} was written with {extra.get('loop')}, "
                    f"this run has {loop_identity}; the data order would differ"
                )
            sums, count = dict(extra["epoch_sums"]), int(extra["epoch_count"])
            _drop_records_after(metrics_path, resume_step)

    def checkpoint(state):
        extra = {"loop": loop_identity, "epoch_sums": sums, "epoch_count": count}
        save_checkpoint(
            checkpoint_dir, state, config=training.config, vocabulary=vocabulary, extra=extra
        )

    def due(done: int) -> bool:  # the schedule writes a checkpoint after step `done`
        every = checkpoint_every or 0
        return done % steps_per_epoch == 0 or (every > 0 and done % every == 0)

    def save_reached():  # on a stop request: keep the steps done since the last checkpoint
        done = int(state.step)
        if checkpoint_dir is not None and done > start and not due(done):
            checkpoint(state)

    # Data parallel on a mesh (`parallel.use_mesh`): batches split over the devices, the
    # state replicated; XLA reduces the gradients.  No mesh: one device, the same code,
    # the state committed to it as the step's outputs are (`parallel.place`).
    mesh = parallel.current_mesh()
    if mesh is not None:
        parallel.check_divisible(batch_size, mesh, "the batch size")
    state = parallel.place(state, mesh)
    history: list[dict] = []
    start = int(state.step)
    batches, batches_epoch = None, -1
    bar = tqdm(total=total_steps, initial=start, disable=not progress, desc=training.name)
    began = time.perf_counter()
    try:
        for step in interrupts.steps(range(start, total_steps), save_reached):
            epoch, index = divmod(step, steps_per_epoch)
            if epoch != batches_epoch:
                batches, batches_epoch = epoch_batches(seed, epoch, n, batch_size), epoch
            batch = {k: np.asarray(v[batches[index]]) for k, v in data.items()}
            batch = parallel.shard_batch(batch, mesh)
            state, metrics = training.train_step(state, batch, step_key(seed, step))
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            done = step + 1
            bar.update(1)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}", refresh=False)

            if done % steps_per_epoch == 0:
                record = {"epoch": epoch + 1, "step": done}
                record |= {f"train_{k}": v / count for k, v in sums.items()}
                if eval_data is not None:
                    evaluated = evaluate(training, state.params, eval_data, batch_size)
                    record |= {f"eval_{k}": v for k, v in evaluated.items()}
                record["elapsed_s"] = time.perf_counter() - began
                history.append(record)
                if metrics_path is not None:
                    _append_jsonl(metrics_path, record)
                sums, count = {}, 0
            if checkpoint_dir is not None and due(done):
                checkpoint(state)
            if on_step is not None:
                on_step(done, metrics)
    finally:
        bar.close()
    return state, history
