"""Building a dataset: demonstrations generated, decomposed into subgoals, split.

`build_dataset` runs the demonstration generator (`demos.make_generate`) chunk by chunk
until enough trajectories are kept, computes every asked-for decomposition of each
(`compute_subgoals`: the subgoals of `subgoals.py` and their boundaries, found by
replaying the trajectory in the true env), splits them by task instance
(`demos.split_by_task`: no task instance is in two splits, and the held-out splits are
distinct instances, one trajectory each) and writes the manifest
that `storage` saves beside the arrays.  The sizes of the pipeline's runs are the presets'
(`scope_jax.presets`).

Which trajectories are kept: the generator's successful ones (a trajectory that hit the
step cap is discarded), minus the rare ones whose `f_dc` cannot be computed (a recipe
cycle among the crafts of the trajectory); both are counted in the statistics.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.data import subgoals as sg
from scope_jax.data.demos import DemoConfig, Demos, demo_stats, make_generate, split_by_task
from scope_jax.data.storage import FORMAT, FORMAT_VERSION, world_fingerprint
from scope_jax.data.types import (
    COMPLETION,
    SPLITS,
    Dataset,
    Split,
    SubgoalSet,
    check_decompositions,
    ragged_rows,
)
from scope_jax.env.replay import action_from_fields, replay_counts
from scope_jax.env.types import ActionKind
from scope_jax.world.compiled import World
from scope_jax.world.recipes import RecipeBook

GENERATOR_VERSION = "demos-1"  # bump when scope_jax.data.demos changes what it generates
# How `split_by_task` splits (recorded in the manifest; datasets before it lack the field
# and counted their held-out splits in trajectories, copies of one instance included).
SPLIT_RULE = "held-out splits of distinct task instances, one trajectory each"


def _bucket(n: int, smallest: int = 8) -> int:
    """The power of two >= n (at least `smallest`): few distinct shapes, few compiles."""
    return max(smallest, 1 << max(0, int(n) - 1).bit_length())


@functools.partial(jax.jit, static_argnames=("steps",))
def _replay_states(
    world: World, goal, kind, item, count, inputs, input_counts, n_inputs, length, steps: int
):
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
        world,
        goals,
        cut(demos.kind),
        cut(demos.item),
        cut(demos.count),
        cut(demos.inputs),
        cut(demos.input_counts),
        cut(demos.n_inputs),
        length,
        steps=steps,
    )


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
            + [
                np.asarray(getattr(demos, f)[s, crafts]).tobytes()
                for f in ("item", "count", "inputs", "input_counts", "n_inputs")
            ]
        )
        if key not in self.cache:
            trajectory = sg.Trajectory(
                goal=goal,
                kind=demos.kind[s],
                item=demos.item[s],
                inputs=demos.inputs[s],
                input_counts=demos.input_counts[s],
                n_inputs=demos.n_inputs[s],
                valid=demos.valid[s],
                length=length,
                count=demos.count[s],
            )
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


def _batch_subgoals(
    name: str, fdc: list, goals: np.ndarray, demos: Demos, index: np.ndarray, states: np.ndarray
) -> _Ragged:
    """Subgoal rows of decomposition `name` for the trajectories `index` (a failed f_dc
    gives no rows; the trajectory is dropped later)."""
    b_size = index.size
    if name == "flat":
        return _Ragged(
            np.ones(b_size, np.int64),
            goals[index, None].astype(np.int16),
            np.ones((b_size, 1), np.int16),
        )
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

        def pad(a, fill, w=width):
            return np.pad(a, ((0, 0), (0, w - a.shape[1])), constant_values=fill)

        items = np.concatenate([pad(c[2], -1) for c in chunks])
        counts = np.concatenate([pad(c[3], 0) for c in chunks])
        bounds = np.concatenate([c[4] for c in chunks])
        starts = np.cumsum(n) - n
        position = np.empty(demos.n, np.int64)
        position[traj] = np.arange(traj.size)  # trajectory -> its place in batch order
        wanted = position[keep]
        rows = ragged_rows(starts[wanted], n[wanted])
        sets[name] = SubgoalSet(
            name=name,
            completion=COMPLETION[name],
            n=n[wanted].astype(np.int16),
            items=items[rows].astype(np.int16),
            counts=counts[rows].astype(np.int16),
            boundaries=bounds[rows].astype(np.int16),
        )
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


_GENERATORS: dict[tuple[DemoConfig, int], tuple[World, Callable]] = {}


def jitted_generator(config: DemoConfig, world: World):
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
    and split them by task instance: test and valid hold `n_test` / `n_valid` distinct
    instances, a trajectory each, and train every trajectory of the other instances (a
    little under `n_train` when held-out instances had copies, which go to no split; the
    manifest's `stats.held_out_copies_dropped` counts them).  Chunk c of the generator runs on
    `fold_in(split(key(seed))[0], c)`; the split uses `split(key(seed))[1]`.
    `progress(kept, total)` is called after each chunk."""
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    names = check_decompositions(decompositions)
    for field, value in (("n_train", n_train), ("n_valid", n_valid), ("n_test", n_test)):
        if value < 0 or (field == "n_train" and value < 1):
            raise ValueError(
                f"{field} must be {'>= 1' if field == 'n_train' else '>= 0'}, got {value}"
            )
    world = default_world() if world is None else world
    book = default_book() if book is None else book
    total = n_train + n_valid + n_test
    started = time.perf_counter()
    key_generate, key_split = jax.random.split(jax.random.key(seed))
    generate = jitted_generator(config, world)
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
        # Copies of held-out task instances beyond their one trajectory (`split_by_task`).
        "held_out_copies_dropped": int(index["dropped"].size),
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
        "split": SPLIT_RULE,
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


def format_summary(manifest: dict) -> str:
    """The end-of-run summary of `scope-jax data` (from a manifest)."""
    stats, demos = manifest["stats"], manifest["stats"]["demos"]
    sizes = ", ".join(f"{k} {v}" for k, v in manifest["sizes"].items())
    lines = [
        f"trajectories: {stats['kept']} ({sizes}); started {stats['started']}",
    ]
    if "held_out_copies_dropped" in stats:  # manifests from before the instance split: none
        lines.append(
            f"held-out splits: one trajectory per distinct task instance; "
            f"{stats['held_out_copies_dropped']} other copies of those instances in no split"
        )
    lines += [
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
