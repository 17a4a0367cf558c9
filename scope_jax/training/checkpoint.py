"""Orbax checkpoints of a TrainState with the config and vocabulary it belongs to.

Layout (an orbax CheckpointManager directory, one sub-directory per step):
  <dir>/<step>/state  params + optimiser state + step (StandardSave)
  <dir>/<step>/meta   JSON: format version, config (typed dict), vocabulary (token strings),
                      `extra` (what a loop needs to resume exactly, e.g. running metric sums)

Restoring first reads `meta` and refuses a config or vocabulary other than the one asked
for, naming each differing field or the first differing token; only then are arrays read.
Saving is synchronous so a crash right after `save_checkpoint` cannot lose the step, and
runs as an `interrupts.critical` section: Ctrl-C or SIGTERM waits for the write to finish.
Orbax writes a step into a temporary folder and renames it when complete, so a process
killed mid-write (SIGKILL) leaves only that temporary folder, which the next open of the
directory deletes; a step that is there is whole.  A step folder damaged afterwards (a file
removed or truncated) is reported as `DamagedCheckpointError`, naming the file.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import re
import shutil
from collections.abc import Sequence
from typing import Any

import jax
import orbax.checkpoint as ocp

from scope_jax import interrupts
from scope_jax.errors import ConfigError
from scope_jax.models.config import config_differences, config_to_dict
from scope_jax.training.train_state import TrainState

FORMAT_VERSION = 1
STATE, META = "state", "meta"


class CheckpointMismatchError(ValueError):
    """The checkpoint was written for another config or vocabulary."""


class DamagedCheckpointError(ConfigError):
    """A checkpoint step folder is incomplete or unreadable (a file removed or truncated)."""


# What orbax leaves of a step whose write never finished (killed mid-save).
TMP_PATTERN = "*.orbax-checkpoint-tmp*"

# Files every step folder of this layout holds once its write has finished.
_REQUIRED = ("_CHECKPOINT_METADATA", f"{META}/metadata", f"{STATE}/_METADATA",
             f"{STATE}/manifest.ocdbt")  # fmt: skip


def remove_unfinished(directory) -> list[str]:
    """Delete the temporary folders of writes that never finished; returns their paths."""
    found = sorted(glob.glob(os.path.join(os.fspath(directory), TMP_PATTERN)))
    for path in found:
        if os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)
        else:
            os.remove(path)
    return found


def _manager(directory, max_to_keep: int | None = 2) -> ocp.CheckpointManager:
    if os.path.isdir(directory):
        remove_unfinished(directory)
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
    with interrupts.critical(), _manager(directory, max_to_keep) as manager:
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
    _check_complete(directory, step)
    with _reading(directory, step), _manager(directory) as manager:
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
    _check_complete(directory, step)
    meta = read_checkpoint_meta(directory, step)
    problems = compatibility_problems(meta, config, vocabulary)
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {directory} (step {step}) does not match:\n  " + "\n  ".join(problems)
        )
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    with _reading(directory, step), _manager(directory) as manager:
        restored = manager.restore(
            step, args=ocp.args.Composite(**{STATE: ocp.args.StandardRestore(abstract)})
        )
    return restored[STATE], dict(meta.get("extra", {}))


def _step_dir(directory, step: int) -> str:
    return os.path.join(os.path.abspath(os.fspath(directory)), str(step))


def _what_to_do(directory) -> str:
    """Advice for a damaged checkpoint: only the work it holds is to be redone."""
    directory = os.path.abspath(os.fspath(directory))
    owner = os.path.dirname(directory)  # the stage (or training run) folder
    run = os.path.dirname(owner)
    if os.path.exists(os.path.join(run, "run.json")):
        try:
            with open(os.path.join(run, "run.json")) as fp:
                found = json.load(fp)
            command = (f"scope-jax run --preset {found['preset']} --seed {found['seed']} "
                       f"--subgoals {found['subgoals']} --out {run}")  # fmt: skip
        except (OSError, ValueError, KeyError, TypeError):
            command = f"scope-jax run --preset PRESET --seed SEED --out {run}"  # the run's own
        return (
            f"the {os.path.basename(owner)!r} stage's trained state is lost; delete "
            f"{owner} and rerun `{command}` to train that stage again (training is "
            "deterministic; the other stages are kept)"
        )
    return f"the state saved there is lost; delete {directory} and train again"


def _check_complete(directory, step: int) -> None:
    folder = _step_dir(directory, step)
    missing = [name for name in _REQUIRED if not os.path.exists(os.path.join(folder, name))]
    if missing:
        raise DamagedCheckpointError(
            f"damaged checkpoint {folder}: {os.path.join(folder, missing[0])} is missing"
            f"{f' (and {len(missing) - 1} more file(s))' if len(missing) > 1 else ''}; "
            + _what_to_do(directory)
        )


@contextlib.contextmanager
def _reading(directory, step: int):
    """Orbax's own errors for an unreadable step (truncated data: OUT_OF_RANGE, a pytree
    that no longer matches its metadata) as one `DamagedCheckpointError` naming it."""
    try:
        yield
    except (CheckpointMismatchError, ConfigError, KeyboardInterrupt):
        raise
    except Exception as error:  # noqa: BLE001 -- any failure to read is damage here
        folder = _step_dir(directory, step)
        chain, cause = [], error
        while cause is not None and len(chain) < 8:  # tensorstore's words sit in the causes
            chain.append(" ".join(str(cause).split()).split(" [tensorstore_spec")[0])
            cause = cause.__cause__ or cause.__context__
        named = re.findall(re.escape(folder) + r"/[^\s'\",)\\]+", " ".join(chain))
        file = max(named, key=len) if named else None  # the deepest path named
        where = f" ({file})" if file else ""
        detail = next((c for c in chain if file and file in c), chain[0])
        raise DamagedCheckpointError(
            f"damaged checkpoint {folder}{where}: cannot be read "
            f"({type(error).__name__}: {detail[:300]}); " + _what_to_do(directory)
        ) from None
