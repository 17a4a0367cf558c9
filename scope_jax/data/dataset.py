"""Stored demonstration datasets (SPEC.md §2): generation with subgoals, saving, loading.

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

Inventories are not stored: they are an exact function of the actions (`replay_states`).
Token ids are not stored either: every rendering is a function of these arrays and of the
tokenizer, whose fingerprint the manifest pins (`scope_jax.data.corpus` renders them).
The subgoals stored are the *true* ones; what the agents see under `remap-p` is
`shown_items(name, items)` (the fixed remapping of `subgoals.remap_permutation`).

Loading checks the format version and the world / tokenizer fingerprints against the
running code and refuses a mismatch with a message naming what differs.  Saving writes a
temporary sibling folder and renames it into place, so an interrupted run never leaves a
folder that loads.

Which trajectories are kept: the generator's successful ones (a trajectory that hit the
step cap is discarded), minus the rare ones whose `f_dc` cannot be computed (a recipe
cycle among the crafts of the trajectory); both are counted in the statistics.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.data import subgoals as sg
from scope_jax.data.demos import DemoConfig, Demos, demo_stats, make_generate, split_by_task
from scope_jax.env.replay import action_from_fields, replay_counts
from scope_jax.env.types import ActionKind
from scope_jax.errors import ConfigError
from scope_jax.world.compiled import World
from scope_jax.world.recipes import RecipeBook

FORMAT = "scope-jax-demos"
FORMAT_VERSION = 1
GENERATOR_VERSION = "demos-1"  # bump when scope_jax.data.demos changes what it generates
SPLITS = ("train", "valid", "test")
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

COMPLETION = {name: ("presence" if name == "noqty" else "count") for name in sg.DECOMPOSITIONS}


class DatasetError(ConfigError):
    """A dataset folder that cannot be loaded by this code (mismatch or damage)."""


# ---------------------------------------------------------------------------------------
# Fingerprints
# ---------------------------------------------------------------------------------------


def world_fingerprint(book: RecipeBook) -> str:
    """sha256 (first 16 hex digits) over the book's commands and items, in order: the
    command ids and item indices a dataset stores mean the same only under equal prints."""
    text = "commands\n" + "\n".join(book.commands) + "\nitems\n" + "\n".join(book.items)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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


# ---------------------------------------------------------------------------------------
# In-memory dataset
# ---------------------------------------------------------------------------------------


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
        rows = _ragged_rows(self.offsets[index], self.n[index].astype(np.int64))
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


def _ragged_rows(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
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


# ---------------------------------------------------------------------------------------
# Replay and subgoal computation (batched, jitted)
# ---------------------------------------------------------------------------------------


def _bucket(n: int, smallest: int = 8) -> int:
    """The power of two >= n (at least `smallest`): few distinct shapes, few compiles."""
    return max(smallest, 1 << max(0, int(n) - 1).bit_length())


@functools.partial(jax.jit, static_argnames=("steps",))
def _replay_states(world: World, goal, kind, item, count, inputs, input_counts, n_inputs, length,
                   steps: int):  # fmt: skip
    """Inventories s_0 .. s_steps ([B, steps + 1, I]) of trajectories replayed in the true
    env (`core.step`, no task-command check), frozen after each trajectory's length."""

    def one(goal, kind, item, count, inputs, input_counts, n_inputs, length):
        actions = action_from_fields(kind, item, count, inputs, input_counts, n_inputs)
        return replay_counts(world, goal, actions, length)[0]

    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    args = (goal, kind, item, count, inputs, input_counts, n_inputs, length)
    return jax.vmap(one)(*map(i32, args))


def replay_states(world: World, demos: Demos, index: np.ndarray, steps: int | None = None):
    """Dense inventories `[len(index), steps + 1, n_items]` (a jax array) of the
    trajectories at `index`: s_0 (empty) .. s_steps, frozen after each length.  `steps`
    defaults to a power-of-two bucket of the longest of them."""
    index = np.asarray(index)
    length = np.asarray(demos.length)[index]
    steps = _bucket(int(length.max()) if length.size else 1) if steps is None else steps
    goals = np.asarray(world.goals)[np.asarray(demos.goal_index)[index].astype(np.int64)]
    cut = lambda x: np.asarray(x)[index, :steps]  # noqa: E731
    return _replay_states(
        world, goals, cut(demos.kind), cut(demos.item), cut(demos.count), cut(demos.inputs),
        cut(demos.input_counts), cut(demos.n_inputs), length, steps=steps,
    )  # fmt: skip


def _sparse_rows(dense: np.ndarray, width: int | None = None):
    """Count vectors [N, I] -> (items [N, E] ascending, -1 padded; counts [N, E]) with E
    the widest row (or `width`), vectorized."""
    rows, cols = np.nonzero(dense > 0)
    per_row = np.bincount(rows, minlength=dense.shape[0])
    width = max(1, int(per_row.max(initial=0))) if width is None else width
    if per_row.max(initial=0) > width:
        raise ValueError(f"a subgoal names {int(per_row.max())} items, more than {width}")
    rank = np.arange(rows.size) - (np.cumsum(per_row) - per_row)[rows]
    items = np.full((dense.shape[0], width), -1, np.int16)
    counts = np.zeros((dense.shape[0], width), np.int16)
    items[rows, rank] = cols
    counts[rows, rank] = dense[rows, cols]
    return items, counts


@jax.jit
def _boundaries(states, length, items, counts, exists, first, presence):
    """The paper's i_k for subgoal rows `[B, R, E]` (several decompositions one after
    the other; `first[r]` restarts the search at 0, `presence[r]` is the no-quantity
    rule): the first state index i >= the last reached boundary, i <= length, whose
    inventory satisfies the row; -1 if none (the search then goes on from the last
    reached one), exactly as `subgoals.subgoal_boundaries`."""

    def one(states, length, items, counts, exists, first, presence):
        held = jnp.take_along_axis(states[:, None, :], jnp.maximum(items, 0)[None], 2).reshape(
            states.shape[0], *items.shape
        )  # [T + 1, R, E]
        need = jnp.where(presence[None, :, None], 1, counts[None])
        ok = jnp.all((items[None] < 0) | (held >= need), axis=2)  # [T + 1, R]
        index = jnp.arange(states.shape[0])
        ok = ok & (index[:, None] <= length)

        def scan(start, r):
            start = jnp.where(first[r], 0, start)
            hit = ok[:, r] & (index >= start)
            found = jnp.any(hit) & exists[r]
            at = jnp.argmax(hit)
            return jnp.where(found, at, start), jnp.where(found, at, -1)

        _, out = jax.lax.scan(scan, jnp.int32(0), jnp.arange(items.shape[0]))
        return out

    return jax.vmap(one)(states, length, items, counts, exists, first, presence)


class _FdcCache:
    """f_dc depends only on the goal and the craft steps (every craft, failed or not), and
    many demonstrations of a goal craft the same way: memoize on exactly that.  Values:
    (items [K], counts [K]) (f_dc's subgoals name one item each), or None for a recipe
    cycle."""

    def __init__(self, world: World):
        self.world = world
        self.cache: dict[bytes, tuple[np.ndarray, np.ndarray] | None] = {}

    def __call__(self, goal: int, demos: Demos, s: int):
        length = int(demos.length[s])
        crafts = np.flatnonzero(demos.kind[s, :length] == ActionKind.CRAFT)
        key = b"".join(
            [np.int32(goal).tobytes(), crafts.astype(np.int16).tobytes()]
            + [np.asarray(getattr(demos, f)[s, crafts]).tobytes()
               for f in ("item", "count", "inputs", "input_counts", "n_inputs")]
        )  # fmt: skip
        if key not in self.cache:
            trajectory = sg.Trajectory(
                goal=goal, kind=demos.kind[s], item=demos.item[s], inputs=demos.inputs[s],
                input_counts=demos.input_counts[s], n_inputs=demos.n_inputs[s],
                valid=demos.valid[s], length=length, count=demos.count[s],
            )  # fmt: skip
            try:
                rows = sg.f_dc(trajectory, self.world)
            except ValueError:  # a recipe cycle among the crafts: f_dc cannot expand it
                self.cache[key] = None
            else:
                if np.any((rows > 0).sum(1) != 1):
                    raise AssertionError("an f_dc subgoal names more than one item")
                self.cache[key] = (rows.argmax(1).astype(np.int16), rows.max(1).astype(np.int16))
        return self.cache[key]


@dataclasses.dataclass
class _Ragged:
    """Per-trajectory subgoal rows of one batch: trajectory b owns n[b] rows."""

    n: np.ndarray  # [B]
    items: np.ndarray  # [N, E]
    counts: np.ndarray  # [N, E]


def _batch_subgoals(name: str, fdc: list, goals: np.ndarray, demos: Demos, index: np.ndarray,
                    states: np.ndarray) -> _Ragged:  # fmt: skip
    """Subgoal rows of decomposition `name` for the trajectories `index` (a failed f_dc
    gives no rows; the trajectory is dropped later)."""
    b_size = index.size
    if name == "flat":
        return _Ragged(np.ones(b_size, np.int64), goals[index, None].astype(np.int16),
                       np.ones((b_size, 1), np.int16))  # fmt: skip
    if name == "hand":  # the inventory after each successful craft
        steps = states.shape[1] - 1
        length = np.asarray(demos.length)[index][:, None]
        craft = (np.asarray(demos.kind)[index, :steps] == ActionKind.CRAFT) & np.asarray(
            demos.valid
        )[index, :steps]
        craft &= np.arange(steps)[None, :] < length
        b, t = np.nonzero(craft)
        items, counts = _sparse_rows(states[b, t + 1])
        return _Ragged(np.bincount(b, minlength=b_size), items, counts)
    parts = [f if f is not None else (np.zeros(0, np.int16),) * 2 for f in fdc]
    n = np.array([p[0].size for p in parts], np.int64)
    items = np.concatenate([p[0] for p in parts])[:, None]
    counts = np.concatenate([p[1] for p in parts])[:, None]
    if name == "noqty":
        counts = np.ones_like(counts)
    return _Ragged(n, items, counts)


def compute_subgoals(
    demos: Demos, world: World, names: Sequence[str], batch: int = 1024
) -> tuple[dict[str, SubgoalSet], np.ndarray]:
    """Every decomposition in `names` of every (successful) trajectory, with boundaries.

    Returns the subgoal sets over the trajectories that could be decomposed and the
    boolean mask of those (False: `f_dc` hit a recipe cycle; only when an `f_dc`-based
    decomposition is asked for).  Trajectories are replayed in batches of similar length
    (`_bucket`), so the scan runs to ~the longest of its batch, not to `max_steps`; row
    and entry counts are bucketed too, so a whole run compiles a handful of shapes."""
    names = check_decompositions(names)
    goals = np.asarray(world.goals)[np.asarray(demos.goal_index).astype(np.int64)]
    fdc_cache = _FdcCache(world)
    needs_fdc = any(n in ("llm", "noqty") or n.startswith("remap-") for n in names)
    ok = np.ones(demos.n, bool)
    order = np.argsort(np.asarray(demos.length), kind="stable")
    collected: dict[str, list] = {n: [] for n in names}  # (n, items, counts, boundaries)
    for start in range(0, demos.n, batch):
        index = order[start : start + batch]
        padded = np.concatenate([index, np.full(batch - index.size, index[0])])
        states = replay_states(world, demos, padded)  # [B, T + 1, I]
        states_host = np.asarray(states)[: index.size]
        fdc = [fdc_cache(int(goals[s]), demos, s) for s in index] if needs_fdc else []
        if needs_fdc:
            ok[index] = [f is not None for f in fdc]
        parts = [_batch_subgoals(n, fdc, goals, demos, index, states_host) for n in names]
        # Pack every decomposition's rows of a trajectory one after the other: [B, R, E].
        totals = np.sum([p.n for p in parts], axis=0)
        r_max = _bucket(int(totals.max()), 16)
        e_max = _bucket(max(p.items.shape[1] for p in parts), 16)
        shape = (batch, r_max, e_max)
        items, counts = np.full(shape, -1, np.int32), np.zeros(shape, np.int32)
        exists, first, presence = (np.zeros((batch, r_max), bool) for _ in range(3))
        offset = np.zeros(index.size, np.int64)
        where = []
        for name, p in zip(names, parts, strict=True):
            b = np.repeat(np.arange(index.size), p.n)
            r = offset[b] + np.arange(b.size) - np.repeat(np.cumsum(p.n) - p.n, p.n)
            items[b, r, : p.items.shape[1]] = p.items
            counts[b, r, : p.counts.shape[1]] = p.counts
            exists[b, r] = True
            presence[b, r] = COMPLETION[name] == "presence"
            first[np.flatnonzero(p.n), offset[p.n > 0]] = True
            where.append((b, r))
            offset += p.n
        lengths = np.asarray(demos.length)[padded].astype(np.int32)
        out = np.asarray(_boundaries(states, lengths, items, counts, exists, first, presence))
        for name, p, (b, r) in zip(names, parts, where, strict=True):
            collected[name].append((index, p.n, p.items, p.counts, out[b, r]))
    # Back to the trajectories' order, without the ones f_dc could not decompose.
    keep = np.flatnonzero(ok)
    sets = {}
    for name in names:
        chunks = collected[name]
        traj = np.concatenate([c[0] for c in chunks])
        n = np.concatenate([c[1] for c in chunks]).astype(np.int64)
        width = max(c[2].shape[1] for c in chunks)
        pad = lambda a, fill, w=width: np.pad(a, ((0, 0), (0, w - a.shape[1])),  # noqa: E731
                                               constant_values=fill)  # fmt: skip
        items = np.concatenate([pad(c[2], -1) for c in chunks])
        counts = np.concatenate([pad(c[3], 0) for c in chunks])
        bounds = np.concatenate([c[4] for c in chunks])
        starts = np.cumsum(n) - n
        position = np.empty(demos.n, np.int64)
        position[traj] = np.arange(traj.size)  # trajectory -> its place in batch order
        wanted = position[keep]
        rows = _ragged_rows(starts[wanted], n[wanted])
        sets[name] = SubgoalSet(
            name=name, completion=COMPLETION[name], n=n[wanted].astype(np.int16),
            items=items[rows].astype(np.int16), counts=counts[rows].astype(np.int16),
            boundaries=bounds[rows].astype(np.int16),
        )  # fmt: skip
    return sets, ok


def subgoal_stats(subgoals: SubgoalSet, demos: Demos) -> dict:
    """Subgoals per trajectory, and how many are never reached (dropped from Φ / Φ0) or
    reached with an empty subtrajectory."""
    n = subgoals.n.astype(np.int64)
    reached = subgoals.boundaries >= 0
    traj_of_row = np.repeat(np.arange(n.size), n)
    # A reached row's subtrajectory is empty when its boundary equals the previous reached one.
    prev = np.full(reached.size, 0, np.int64)
    last_by_traj = np.zeros(n.size, np.int64)
    for r in np.flatnonzero(reached):  # rows in order; boundaries are non-decreasing
        t = traj_of_row[r]
        prev[r] = last_by_traj[t]
        last_by_traj[t] = subgoals.boundaries[r]
    empty = reached & (subgoals.boundaries == prev)
    last_rows = np.cumsum(n) - 1
    return {
        "subgoals_per_trajectory_mean": float(n.mean()) if n.size else 0.0,
        "subgoals_per_trajectory_max": int(n.max()) if n.size else 0,
        "subgoals": int(n.sum()),
        "unreached": int((~reached).sum()),
        "unreached_share": float((~reached).mean()) if reached.size else 0.0,
        "trajectories_with_unreached": int(np.unique(traj_of_row[~reached]).size),
        "empty_subtrajectories": int(empty.sum()),
        "last_subgoal_reached_at_end": bool(
            np.all(subgoals.boundaries[last_rows[n > 0]] == np.asarray(demos.length)[n > 0])
        ),
    }


# ---------------------------------------------------------------------------------------
# Generation
# ---------------------------------------------------------------------------------------


_GENERATORS: dict[tuple[DemoConfig, int], tuple[World, Callable]] = {}


def _jitted_generator(config: DemoConfig, world: World):
    """One compiled generator per (config, world) for the process: repeated CLI runs (in
    tests, in a notebook) compile it once."""
    cached = _GENERATORS.get((config, id(world)))
    if cached is None or cached[0] is not world:
        if len(_GENERATORS) >= 4:
            _GENERATORS.pop(next(iter(_GENERATORS)))
        cached = (world, jax.jit(make_generate(config, world)))
        _GENERATORS[(config, id(world))] = cached  # holding `world` keeps its id unique
    return cached[1]


def _concat_sets(parts: list[dict[str, SubgoalSet]]) -> dict[str, SubgoalSet]:
    out = {}
    for name in parts[0]:
        sets = [p[name] for p in parts]
        width = max(s.items.shape[1] for s in sets)

        def widen(a, fill, w=width):
            return np.pad(a, ((0, 0), (0, w - a.shape[1])), constant_values=fill)

        out[name] = dataclasses.replace(
            sets[0],
            n=np.concatenate([s.n for s in sets]),
            items=np.concatenate([widen(s.items, -1) for s in sets]),
            counts=np.concatenate([widen(s.counts, 0) for s in sets]),
            boundaries=np.concatenate([s.boundaries for s in sets]),
        )
    return out


def build_dataset(
    config: DemoConfig,
    seed: int,
    n_train: int,
    n_valid: int,
    n_test: int,
    decompositions: Sequence[str],
    world: World | None = None,
    book: RecipeBook | None = None,
    preset: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Dataset:
    """Generate `n_train + n_valid + n_test` kept trajectories from `seed`, decompose them,
    and split them by task instance.  Chunk c of the generator runs on
    `fold_in(split(key(seed))[0], c)`; the split uses `split(key(seed))[1]`.
    `progress(kept, total)` is called after each chunk."""
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    names = check_decompositions(decompositions)
    for field, value in (("n_train", n_train), ("n_valid", n_valid), ("n_test", n_test)):
        if value < 0 or (field == "n_train" and value < 1):
            raise ValueError(f"{field} must be {'>= 1' if field == 'n_train' else '>= 0'}, "
                             f"got {value}")  # fmt: skip
    world = default_world() if world is None else world
    book = default_book() if book is None else book
    total = n_train + n_valid + n_test
    started = time.perf_counter()
    key_generate, key_split = jax.random.split(jax.random.key(seed))
    generate = _jitted_generator(config, world)
    demo_parts, set_parts = [], []
    kept = n_started = n_capped = n_cycles = chunk = 0
    timing = {"generate_s": 0.0, "decompose_s": 0.0}
    while kept < total:
        t0 = time.perf_counter()
        demos = jax.device_get(generate(jax.random.fold_in(key_generate, chunk)))
        t1 = time.perf_counter()
        chunk += 1
        success = np.asarray(demos.success)
        n_started += success.size
        n_capped += int((~success).sum())
        demos = jax.tree.map(lambda x, m=success: np.asarray(x)[m], demos)
        sets, ok = compute_subgoals(demos, world, names)
        n_cycles += int((~ok).sum())
        good = np.flatnonzero(ok)[: total - kept]
        demo_parts.append(jax.tree.map(lambda x, g=good: x[g], demos))
        set_parts.append({k: v.select(np.arange(good.size)) for k, v in sets.items()})
        kept += good.size
        timing["generate_s"] += t1 - t0
        timing["decompose_s"] += time.perf_counter() - t1
        if progress is not None:
            progress(kept, total)
        if chunk >= 4 and kept == 0:
            raise RuntimeError("no trajectory reached its goal: check the DemoConfig")
    demos = jax.tree.map(lambda *xs: np.concatenate(xs), *demo_parts)
    sets = _concat_sets(set_parts)
    index = split_by_task(demos, key_split, n_valid=n_valid, n_test=n_test)
    splits = {
        name: Split(
            jax.tree.map(lambda x, i=index[name]: x[i], demos),
            {k: v.select(index[name]) for k, v in sets.items()},
        )
        for name in SPLITS
    }
    tokenizer = default_tokenizer()
    stats = {
        "started": n_started,
        "kept": kept,
        "discarded_step_cap": n_capped,
        "discarded_fdc_cycle": n_cycles,
        "discard_rate": float((n_capped + n_cycles) / max(n_started, 1)),
        "chunks": chunk,
        "demos": demo_stats(demos),
        "subgoals": {name: subgoal_stats(sets[name], demos) for name in names},
        **timing,
        "build_s": time.perf_counter() - started,
    }
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "package_version": _package_version(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "preset": preset,
        "seed": int(seed),
        "demo_config": _config_dict(config),
        "requested": {"train": n_train, "valid": n_valid, "test": n_test},
        "sizes": {name: splits[name].n for name in SPLITS},
        "max_steps": config.max_steps,
        "decompositions": list(names),
        "completion": {name: COMPLETION[name] for name in names},
        "remap_seed": sg.REMAP_SEED,
        "world_fingerprint": world_fingerprint(book),
        "tokenizer_fingerprint": tokenizer.fingerprint,
        "n_items": world.n_items,
        "task_width": int(demos.commands.shape[1]),
        "stats": stats,
    }
    return Dataset(manifest=manifest, splits=splits)


def _package_version() -> str:
    from scope_jax import __version__

    return __version__


def _config_dict(config: DemoConfig) -> dict:
    out = dataclasses.asdict(config)
    out["capacities"] = list(config.capacities)
    return out


def config_from_dict(fields: dict) -> DemoConfig:
    return DemoConfig(**{**fields, "capacities": tuple(fields["capacities"])})


# ---------------------------------------------------------------------------------------
# Saving and loading
# ---------------------------------------------------------------------------------------


def _split_arrays(split: Split) -> dict[str, np.ndarray]:
    demos = split.demos
    mask = np.asarray(demos.step_mask())
    arrays = {name: np.asarray(getattr(demos, name)).astype(dt)
              for name, dt in _TRAJECTORY_FIELDS.items()}  # fmt: skip
    arrays["commands"] = np.asarray(demos.commands).astype(np.int16)
    for name, dtype in _STEP_FIELDS.items():
        arrays[f"step_{name}"] = np.asarray(getattr(demos, name))[mask].astype(dtype)
    for name, subgoals in split.subgoals.items():
        for field in _SUBGOAL_FIELDS:
            arrays[f"sg__{name}__{field}"] = getattr(subgoals, field)
    return arrays


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fp:
        for block in iter(lambda: fp.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def save_dataset(dataset: Dataset, path: str, overwrite: bool = False) -> str:
    """Write `dataset` to the folder `path` atomically: everything goes to a temporary
    sibling folder, which is renamed to `path` only when complete (an existing `path` is
    refused unless `overwrite`, then replaced)."""
    path = os.path.abspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite)")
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
                "sha256": _sha256(file),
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
        list(_TRAJECTORY_FIELDS) + ["commands"] + [f"step_{n}" for n in _STEP_FIELDS]
        + [f"sg__{n}__{f}" for n in names for f in _SUBGOAL_FIELDS]
    )  # fmt: skip
    missing = [k for k in expected if k not in arrays]
    if missing:
        raise DatasetError(f"{where} lacks arrays: {', '.join(missing)}")
    length = arrays["length"].astype(np.int64)
    n_steps, max_steps = int(length.sum()), int(manifest["max_steps"])
    for field in _STEP_FIELDS:
        if arrays[f"step_{field}"].shape[0] != n_steps:
            raise DatasetError(f"{where}: step_{field} has {arrays[f'step_{field}'].shape[0]} "
                               f"steps, the lengths sum to {n_steps}")  # fmt: skip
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
    path: str, splits: Sequence[str] = SPLITS, book: RecipeBook | None = None, tokenizer=None,
    verify: bool = True,
) -> Dataset:  # fmt: skip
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
        if verify and _sha256(file) != entry["sha256"]:
            raise DatasetError(f"{file} does not match its sha256 in the manifest (damaged)")
        with np.load(file) as arrays:
            out[name] = _unpack_split({k: arrays[k] for k in arrays.files}, manifest, file)
    return Dataset(manifest=manifest, splits=out, path=os.path.abspath(path))


def format_summary(manifest: dict) -> str:
    """The end-of-run summary of `scope-jax data` (from a manifest)."""
    stats, demos = manifest["stats"], manifest["stats"]["demos"]
    sizes = ", ".join(f"{k} {v}" for k, v in manifest["sizes"].items())
    lines = [
        f"trajectories: {stats['kept']} ({sizes}); started {stats['started']}",
        f"length: mean {demos['length_mean']:.2f}, max {demos['length_max']} "
        f"(cap {manifest['max_steps']})",
        f"injected actions: {demos['injected_share']:.2%} of steps; invalid: "
        f"{demos['invalid_share']:.2%} ({demos['invalid_share_of_injected']:.2%} of injected)",
        f"discard rate: {stats['discard_rate']:.3%} (step cap {stats['discarded_step_cap']}, "
        f"f_dc recipe cycle {stats['discarded_fdc_cycle']})",
        "subgoals per trajectory (mean / max; never reached = dropped from Φ/Φ0):",
    ]
    for name, s in stats["subgoals"].items():
        lines.append(
            f"  {name:<11} {s['subgoals_per_trajectory_mean']:6.2f} / "
            f"{s['subgoals_per_trajectory_max']:<3} never reached {s['unreached']} "
            f"({s['unreached_share']:.1%}), empty subtrajectories {s['empty_subtrajectories']}"
        )
    lines.append(
        f"wall time: {stats['build_s']:.1f} s (generate {stats['generate_s']:.1f} s, "
        f"decompose {stats['decompose_s']:.1f} s, save {stats.get('save_s', 0.0):.1f} s)"
    )
    return "\n".join(lines)
