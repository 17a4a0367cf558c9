"""The demonstration dataset in memory: what `build` produces and `storage` saves and loads.

A `Dataset` is a manifest (a plain dict: how the data was made and what it holds) and
its splits (`SPLITS`: train, valid, test, split by task instance).  A `Split` holds the
successful demonstrations (`demos.Demos`, numpy arrays padded to `max_steps`) and, per
decomposition name, a `SubgoalSet`: that decomposition's *true* subgoals of every
trajectory, stored ragged (trajectory s owns rows `offsets[s] : offsets[s] + n[s]`), with
the boundary `i_k` of each (the first state, from the last reached boundary on, whose
inventory satisfies the subgoal; -1 if none).

What the agents see under `remap-p` is not stored: `shown_items` applies the fixed
remapping of `subgoals.remap_permutation` to the true items.  `COMPLETION` names the rule
that decides when a decomposition's subgoal holds (its counts, or only its items'
presence for `noqty`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import numpy as np

from scope_jax.data import subgoals as sg
from scope_jax.data.demos import Demos
from scope_jax.errors import ConfigError

SPLITS = ("train", "valid", "test")

COMPLETION = {name: ("presence" if name == "noqty" else "count") for name in sg.DECOMPOSITIONS}


class DatasetError(ConfigError):
    """A dataset folder that cannot be loaded by this code (mismatch or damage)."""


def check_decompositions(names: Sequence[str]) -> tuple[str, ...]:
    """Known, distinct decomposition names, in the given order."""
    names = tuple(names)
    if not names:
        raise ValueError("at least one decomposition is needed")
    unknown = [n for n in names if n not in sg.DECOMPOSITIONS]
    if unknown:
        raise ValueError(
            f"unknown decomposition(s) {', '.join(map(repr, unknown))}; "
            f"valid: {', '.join(sg.DECOMPOSITIONS)}"
        )
    if len(set(names)) != len(names):
        raise ValueError(f"decompositions listed twice: {', '.join(names)}")
    return names


def shown_items(name: str, items: np.ndarray, n_items: int) -> np.ndarray:
    """The item indices the agents see for stored (true) subgoal items: the same except
    under `remap-p`, where item i is shown as `remap_permutation[i]` (`remap_counts`)."""
    if not name.startswith("remap-"):
        return items
    permutation = sg.remap_permutation(n_items, float(name.split("-", 1)[1]))
    safe = np.maximum(items, 0)
    return np.where(items >= 0, permutation[safe], -1).astype(items.dtype)


@dataclasses.dataclass(frozen=True, eq=False)
class SubgoalSet:
    """One decomposition's true subgoals for S trajectories, ragged: trajectory s owns rows
    `offsets[s] : offsets[s] + n[s]` of `items` / `counts` / `boundaries`."""

    name: str
    completion: str  # "count" | "presence"
    n: np.ndarray  # [S] int16
    items: np.ndarray  # [N, E] int16 item indices, -1 padded
    counts: np.ndarray  # [N, E] int16
    boundaries: np.ndarray  # [N] int16 i_k, -1: never reached

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.n.astype(np.int64))[:-1]]).astype(np.int64)

    @property
    def max_subgoals(self) -> int:
        return int(self.n.max()) if self.n.size else 0

    def rows(self, s: int) -> slice:
        start = int(self.offsets[s])
        return slice(start, start + int(self.n[s]))

    def select(self, index: np.ndarray) -> SubgoalSet:
        index = np.asarray(index, np.int64)
        rows = ragged_rows(self.offsets[index], self.n[index].astype(np.int64))
        return dataclasses.replace(
            self,
            n=self.n[index],
            items=self.items[rows],
            counts=self.counts[rows],
            boundaries=self.boundaries[rows],
        )

    def padded(self, index=None, k: int | None = None):
        """`items [S, K, E]`, `counts [S, K, E]`, `boundaries [S, K]` (-1 beyond `n`) and
        `exists [S, K]` for the trajectories at `index` (all by default)."""
        part = self if index is None else self.select(index)
        k = max(part.max_subgoals, 1) if k is None else k
        s, e = part.n.size, part.items.shape[1]
        slot = np.arange(k)[None, :]
        exists = slot < part.n[:, None]
        items = np.full((s, k, e), -1, np.int16)
        counts = np.zeros((s, k, e), np.int16)
        boundaries = np.full((s, k), -1, np.int16)
        items[exists], counts[exists], boundaries[exists] = (
            part.items,
            part.counts,
            part.boundaries,
        )
        return items, counts, boundaries, exists


def ragged_rows(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated `range(starts[i], starts[i] + lengths[i])`."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    firsts = np.cumsum(lengths) - lengths
    return np.repeat(starts - firsts, lengths) + np.arange(total)


@dataclasses.dataclass(frozen=True, eq=False)
class Split:
    demos: Demos  # numpy arrays, padded to max_steps, every trajectory successful
    subgoals: dict[str, SubgoalSet]

    @property
    def n(self) -> int:
        return self.demos.n

    def select(self, index) -> Split:
        index = np.asarray(index)
        return Split(
            jax.tree.map(lambda x: x[index], self.demos),
            {k: v.select(index) for k, v in self.subgoals.items()},
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    manifest: dict
    splits: dict[str, Split]
    path: str | None = None

    @property
    def decompositions(self) -> tuple[str, ...]:
        return tuple(self.manifest["decompositions"])

    def __getitem__(self, split: str) -> Split:
        if split not in self.splits:
            raise KeyError(f"no split {split!r}; this dataset has {', '.join(self.splits)}")
        return self.splits[split]
