"""Orbax checkpoints of a TrainState with the config and vocabulary it belongs to.

Layout (an orbax CheckpointManager directory, one sub-directory per step):
  <dir>/<step>/state  params + optimiser state + step (StandardSave)
  <dir>/<step>/meta   JSON: format version, config (typed dict), vocabulary (token strings),
                      `extra` (what a loop needs to resume exactly, e.g. running metric sums)

Restoring first reads `meta` and refuses a config or vocabulary other than the one asked
for, naming each differing field or the first differing token; only then are arrays read.
Saving is synchronous so a crash right after `save_checkpoint` cannot lose the step.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import jax
import orbax.checkpoint as ocp

from scope_jax.models.config import config_differences, config_to_dict
from scope_jax.training.train_state import TrainState

FORMAT_VERSION = 1
STATE, META = "state", "meta"


class CheckpointMismatchError(ValueError):
    """The checkpoint was written for another config or vocabulary."""


def _manager(directory, max_to_keep: int | None = 2) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        preservation_policy=ocp.checkpoint_managers.LatestN(max_to_keep),
        enable_async_checkpointing=False,
        create=True,
    )
    return ocp.CheckpointManager(
        os.path.abspath(os.fspath(directory)), options=options, item_names=(STATE, META)
    )


def _check_vocabulary(vocabulary: Sequence[str], config) -> list[str]:
    vocabulary = list(vocabulary)
    bad = [i for i, token in enumerate(vocabulary) if not isinstance(token, str)]
    if bad:
        raise TypeError(f"vocabulary entry {bad[0]} is {vocabulary[bad[0]]!r}, not a string")
    size = getattr(config, "vocab_size", None)
    if size is not None and size != len(vocabulary):
        raise ValueError(f"vocabulary has {len(vocabulary)} tokens but config.vocab_size is {size}")
    return vocabulary


def save_checkpoint(
    directory,
    state: TrainState,
    *,
    config,
    vocabulary: Sequence[str],
    extra: dict[str, Any] | None = None,
    max_to_keep: int | None = 2,
) -> int:
    """Write `state` at its step (overwriting that step if present); returns the step."""
    vocabulary = _check_vocabulary(vocabulary, config)
    step = int(state.step)
    meta = {
        "format": FORMAT_VERSION,
        "config": config_to_dict(config),
        "vocabulary": vocabulary,
        "extra": extra or {},
    }
    with _manager(directory, max_to_keep) as manager:
        if step in manager.all_steps():
            manager.delete(step)
        manager.save(
            step,
            args=ocp.args.Composite(
                **{STATE: ocp.args.StandardSave(state), META: ocp.args.JsonSave(meta)}
            ),
            force=True,
        )
        manager.wait_until_finished()
    return step


def latest_checkpoint_step(directory) -> int | None:
    if not os.path.isdir(directory):
        return None
    with _manager(directory) as manager:
        return manager.latest_step()


def checkpoint_steps(directory) -> list[int]:
    """The steps kept in `directory` (oldest first; empty when there is none)."""
    if not os.path.isdir(directory):
        return []
    with _manager(directory) as manager:
        return sorted(int(s) for s in manager.all_steps())


def read_checkpoint_meta(directory, step: int | None = None) -> dict[str, Any]:
    """The JSON metadata (config, vocabulary, extra) of a step (default: the latest)."""
    step = latest_checkpoint_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    with _manager(directory) as manager:
        restored = manager.restore(step, args=ocp.args.Composite(**{META: ocp.args.JsonRestore()}))
    return dict(restored[META])


def compatibility_problems(meta: dict, config, vocabulary: Sequence[str]) -> list[str]:
    """Every way the checkpoint's config/vocabulary differs from the expected ones."""
    problems = []
    if meta.get("format") != FORMAT_VERSION:
        problems.append(f"format: checkpoint has {meta.get('format')!r}, expected {FORMAT_VERSION}")
    problems += config_differences(config_to_dict(config), meta.get("config", {}), "config.")
    found, expected = list(meta.get("vocabulary", [])), list(vocabulary)
    if len(found) != len(expected):
        problems.append(f"vocabulary: checkpoint has {len(found)} tokens, expected {len(expected)}")
    differing = [i for i, (a, b) in enumerate(zip(found, expected, strict=False)) if a != b]
    if differing:
        i = differing[0]
        problems.append(
            f"vocabulary: {len(differing)} tokens differ, first at id {i}: "
            f"checkpoint has {found[i]!r}, expected {expected[i]!r}"
        )
    return problems


def restore_checkpoint(
    directory,
    target: TrainState,
    *,
    config,
    vocabulary: Sequence[str],
    step: int | None = None,
) -> tuple[TrainState, dict[str, Any]]:
    """(state, extra) from `directory`, shaped like `target` (arrays or ShapeDtypeStructs).

    Raises CheckpointMismatchError listing every differing config field / vocabulary token.
    """
    step = latest_checkpoint_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    meta = read_checkpoint_meta(directory, step)
    problems = compatibility_problems(meta, config, vocabulary)
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {directory} (step {step}) does not match:\n  " + "\n  ".join(problems)
        )
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    with _manager(directory) as manager:
        restored = manager.restore(
            step, args=ocp.args.Composite(**{STATE: ocp.args.StandardRestore(abstract)})
        )
    return restored[STATE], dict(meta.get("extra", {}))
