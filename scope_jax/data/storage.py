"""Dataset folders: the manifest and one compact file per split, saved and loaded.

A dataset is a folder:

    manifest.json      format version, generator version, DemoConfig, seed, sizes,
                       decompositions, world and tokenizer fingerprints, statistics,
                       and each split file's size and sha256
    train.npz          one file per split (trajectories split by task instance with
    valid.npz          `demos.split_by_task`, so no task instance is in two splits)
    test.npz

Inside a split file everything is ragged, so that the `max_steps` padding of `Demos`
(mean length ~8 of 64) is not stored:

* per trajectory: `goal_index`, `commands` (-1 padded), `n_commands`, `length`;
* per step, concatenated over trajectories (trajectory s owns steps
  `offsets[s]:offsets[s] + length[s]`): `step_<field>` for every per-step `Demos` field
  (the structured action, `command`, `injected`, `valid`, `outcome`);
* per decomposition `name`: `sg__<name>__n` (subgoals per trajectory) and, concatenated,
  `sg__<name>__items` / `__counts` (`[N, E]`, the sparse count vectors of
  `subgoals.sparse_subgoals`, -1 padded) and `__boundaries` (`[N]`, the `i_k` of
  `subgoals.subgoal_boundaries`, -1 where the subgoal is never reached).

Inventories are not stored: they are an exact function of the actions
(`build.replay_states`).
Token ids are not stored either: every rendering is a function of these arrays and of the
tokenizer, whose fingerprint the manifest pins (`scope_jax.data.corpus` renders them).
The subgoals stored are the *true* ones (`types.shown_items` gives what the agents see).

Loading checks the format version and the world / tokenizer fingerprints against the
running code and refuses a mismatch with a message naming what differs.  Saving writes a
temporary sibling folder and renames it into place, so an interrupted run never leaves a
folder that loads.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Sequence

import numpy as np

from scope_jax.data.demos import Demos
from scope_jax.data.types import SPLITS, Dataset, DatasetError, Split, SubgoalSet
from scope_jax.world.recipes import RecipeBook

FORMAT = "scope-jax-demos"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"

_TRAJECTORY_FIELDS = {"goal_index": np.int16, "n_commands": np.int16, "length": np.int16}
_STEP_FIELDS = {
    "kind": np.int8,
    "item": np.int16,
    "count": np.int16,
    "inputs": np.int16,
    "input_counts": np.int8,
    "n_inputs": np.int8,
    "command": np.int16,
    "injected": np.bool_,
    "valid": np.bool_,
    "outcome": np.int8,
}
_SUBGOAL_FIELDS = ("n", "items", "counts", "boundaries")


def world_fingerprint(book: RecipeBook) -> str:
    """sha256 (first 16 hex digits) over the book's commands and items, in order: the
    command ids and item indices a dataset stores mean the same only under equal prints."""
    text = "commands\n" + "\n".join(book.commands) + "\nitems\n" + "\n".join(book.items)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _split_arrays(split: Split) -> dict[str, np.ndarray]:
    demos = split.demos
    mask = np.asarray(demos.step_mask())
    arrays = {
        name: np.asarray(getattr(demos, name)).astype(dt) for name, dt in _TRAJECTORY_FIELDS.items()
    }
    arrays["commands"] = np.asarray(demos.commands).astype(np.int16)
    for name, dtype in _STEP_FIELDS.items():
        arrays[f"step_{name}"] = np.asarray(getattr(demos, name))[mask].astype(dtype)
    for name, subgoals in split.subgoals.items():
        for field in _SUBGOAL_FIELDS:
            arrays[f"sg__{name}__{field}"] = getattr(subgoals, field)
    return arrays


def file_sha256(path: str) -> str:
    """The SHA-256 of a file's bytes (hex), read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fp:
        for block in iter(lambda: fp.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def overwrite_problem(path: str) -> str | None:
    """Why `path` may not be replaced by a dataset, or None: only a dataset folder (one
    with a manifest, even a damaged one) or an empty folder may be. A file, or a folder
    of anything else (a run's checkpoints, a mistyped --out), is never deleted."""
    if not os.path.exists(path):
        return None
    if not os.path.isdir(path):
        return f"{path} is a file, not a dataset folder; refusing to replace it"
    if os.path.exists(os.path.join(path, MANIFEST)) or not os.listdir(path):
        return None
    return (f"{path} is not a dataset folder (it has no {MANIFEST}); refusing to replace it "
            "and what it holds")  # fmt: skip


def save_dataset(dataset: Dataset, path: str, overwrite: bool = False) -> str:
    """Write `dataset` to the folder `path` atomically: everything goes to a temporary
    sibling folder, which is renamed to `path` only when complete (an existing `path` is
    refused unless `overwrite`, then replaced; with `overwrite`, anything but a dataset
    folder or an empty one is still refused, `overwrite_problem`)."""
    path = os.path.abspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite)")
    if problem := overwrite_problem(path):
        raise DatasetError(problem)
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.partial-", dir=parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would stay on the renamed folder
    try:
        manifest = dict(dataset.manifest, files={})
        for name, split in dataset.splits.items():
            file = os.path.join(tmp, f"{name}.npz")
            np.savez(file, **_split_arrays(split))
            manifest["files"][name] = {
                "file": f"{name}.npz",
                "bytes": os.path.getsize(file),
                "sha256": file_sha256(file),
            }
        with open(os.path.join(tmp, MANIFEST), "w") as fp:
            json.dump(manifest, fp, indent=2, sort_keys=True)
            fp.write("\n")
        if os.path.exists(path):
            old = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.old-", dir=parent)
            os.replace(path, os.path.join(old, "data"))
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_manifest(path: str) -> dict:
    file = os.path.join(path, MANIFEST)
    if not os.path.isdir(path):
        raise DatasetError(f"no dataset folder at {path}")
    if not os.path.exists(file):
        raise DatasetError(
            f"{path} has no {MANIFEST}: not a dataset, or one whose writing was interrupted"
        )
    try:
        with open(file) as fp:
            return json.load(fp)
    except json.JSONDecodeError as error:
        raise DatasetError(f"{file} is not valid JSON: {error}") from None


def check_manifest(manifest: dict, book: RecipeBook, tokenizer) -> None:
    """Raise `DatasetError` naming every way the dataset differs from the running code."""
    problems = []
    if manifest.get("format") != FORMAT:
        problems.append(f"format is {manifest.get('format')!r}, expected {FORMAT!r}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        age = "older" if isinstance(version, int) and version < FORMAT_VERSION else "newer"
        problems.append(
            f"format version {version} ({age}) differs from this code's {FORMAT_VERSION}"
        )
    world = world_fingerprint(book)
    if manifest.get("world_fingerprint") != world:
        problems.append(
            f"world fingerprint {manifest.get('world_fingerprint')} differs from this "
            f"world's {world} (the recipe book's commands or items changed)"
        )
    if manifest.get("tokenizer_fingerprint") != tokenizer.fingerprint:
        problems.append(
            f"tokenizer fingerprint {manifest.get('tokenizer_fingerprint')} differs from "
            f"this tokenizer's {tokenizer.fingerprint} (the vocabulary changed)"
        )
    if problems:
        raise DatasetError(
            "cannot load this dataset: " + "; ".join(problems) + ". Regenerate it with "
            "`scope-jax data`."
        )


def _unpack_split(arrays, manifest: dict, where: str) -> Split:
    names = manifest["decompositions"]
    expected = (
        list(_TRAJECTORY_FIELDS)
        + ["commands"]
        + [f"step_{n}" for n in _STEP_FIELDS]
        + [f"sg__{n}__{f}" for n in names for f in _SUBGOAL_FIELDS]
    )
    missing = [k for k in expected if k not in arrays]
    if missing:
        raise DatasetError(f"{where} lacks arrays: {', '.join(missing)}")
    length = arrays["length"].astype(np.int64)
    n_steps, max_steps = int(length.sum()), int(manifest["max_steps"])
    for field in _STEP_FIELDS:
        if arrays[f"step_{field}"].shape[0] != n_steps:
            raise DatasetError(
                f"{where}: step_{field} has {arrays[f'step_{field}'].shape[0]} "
                f"steps, the lengths sum to {n_steps}"
            )
    s = length.size
    mask = np.arange(max_steps)[None, :] < length[:, None]
    fields = {}
    for field, dtype in _STEP_FIELDS.items():
        flat = arrays[f"step_{field}"]
        full = np.zeros((s, max_steps, *flat.shape[1:]), dtype)  # the generator pads with 0
        full[mask] = flat
        fields[field] = full
    demos = Demos(
        goal_index=arrays["goal_index"],
        commands=arrays["commands"],
        n_commands=arrays["n_commands"],
        length=arrays["length"],
        success=np.ones(s, bool),
        **fields,
    )
    subgoals = {}
    for name in names:
        parts = {f: arrays[f"sg__{name}__{f}"] for f in _SUBGOAL_FIELDS}
        if (
            parts["n"].shape[0] != s
            or int(parts["n"].astype(np.int64).sum()) != parts["boundaries"].shape[0]
        ):
            raise DatasetError(f"{where}: subgoals of {name!r} do not match the trajectories")
        subgoals[name] = SubgoalSet(name=name, completion=manifest["completion"][name], **parts)
    return Split(demos, subgoals)


def load_dataset(
    path: str,
    splits: Sequence[str] = SPLITS,
    book: RecipeBook | None = None,
    tokenizer=None,
    verify: bool = True,
) -> Dataset:
    """Load a dataset folder written by `save_dataset`, refusing one built with another
    world, tokenizer or format version (`DatasetError` says which).  `verify` checks each
    split file's sha256 against the manifest."""
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book

    book = default_book() if book is None else book
    tokenizer = default_tokenizer() if tokenizer is None else tokenizer
    manifest = read_manifest(path)
    check_manifest(manifest, book, tokenizer)
    out = {}
    for name in splits:
        entry = manifest.get("files", {}).get(name)
        if entry is None:
            raise DatasetError(f"{path} has no split {name!r} (it has {list(manifest['files'])})")
        file = os.path.join(path, entry["file"])
        if not os.path.exists(file):
            raise DatasetError(f"{file} is missing")
        if verify and file_sha256(file) != entry["sha256"]:
            raise DatasetError(f"{file} does not match its sha256 in the manifest (damaged)")
        with np.load(file) as arrays:
            out[name] = _unpack_split({k: arrays[k] for k in arrays.files}, manifest, file)
    return Dataset(manifest=manifest, splits=out, path=os.path.abspath(path))
