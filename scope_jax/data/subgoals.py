"""Subgoal decompositions (`f_dc` and its variants) and subgoal completion (`f_sg`).

Three layers, one job each:

* **Text, for fidelity.** `infer_subgoals_from_trajectory(goal_item, action_lines)` and
  `subgoal_achieved(current_state, subgoal_state)` behave as the LLM-written code of the
  paper's Appendix D, on action strings, with one fix: the code iterates Python sets, so its
  subgoal order changes with string hashing; here the order is fixed (see `_appendix_subgoals`).
* **Structured, for the data pipeline.** One demonstration as numpy arrays of the env's
  structured actions (`Trajectory`); every decomposition returns count vectors over the
  world's items (`[n_subgoals, n_items]`, items in `book.items` order) and the subgoal
  boundaries `i_k` of the paper's eq. (def_subtraj).  All variants sit behind one registry,
  `DECOMPOSITIONS` / `decompose(name, trajectory, world)`.
* **JAX, for training and planning.** `f_sg`, `f_sg_presence`, `remap_counts`,
  `unmap_counts`, `dense_subgoals`: pure, jittable, vmappable array functions.

Which crafts `f_dc` reads: the paper feeds the code the whole demonstration, failed actions
included (Figure 3's first line, "craft 6 birch slab using 3 birch planks", fails), and the
code reads every craft line whatever its outcome.  So does `f_dc` here: `valid` is not
consulted; the last craft line of an item defines its recipe.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from collections import deque
from collections.abc import Callable, Hashable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.env.replay import action_from_fields, replay_counts
from scope_jax.env.types import ActionKind
from scope_jax.world.compiled import SLOT_ITEM, SLOT_TAG, World

# ---------------------------------------------------------------------------------------
# The appendix algorithm on abstract nodes (shared by the text and structured forms)
# ---------------------------------------------------------------------------------------

Recipes = Mapping[Hashable, tuple[int, Sequence[tuple[int, Hashable]]]]


def _check_acyclic(goal: Hashable, recipes: Recipes) -> None:
    """The appendix code loops forever on a recipe cycle reachable from the goal; refuse it."""
    state: dict[Hashable, int] = {}  # 1: on the current path, 2: finished

    def visit(node: Hashable, path: list[Hashable]) -> None:
        state[node] = 1
        for _, ingredient in recipes[node][1]:
            if ingredient not in recipes or state.get(ingredient) == 2:
                continue
            if state.get(ingredient) == 1:
                cycle = path[path.index(ingredient) :] + [ingredient]
                raise ValueError(
                    "the trajectory's craft actions form a recipe cycle, which f_dc cannot "
                    "expand: " + " <- ".join(map(str, cycle))
                )
            visit(ingredient, path + [ingredient])
        state[node] = 2

    visit(goal, [goal])


def _appendix_subgoals(goal: Hashable, recipes: Recipes) -> list[tuple[Hashable, int]]:
    """`infer_subgoals_from_trajectory` from step 2 on, over any hashable nodes.

    `recipes[product] = (output_count, [(count, ingredient), ...])`, ingredients in the
    order the craft action wrote them.  Returns `[(node, required_total), ..., (goal, 1)]`.

    As the appendix code: if the goal has no recipe, `[(goal, 1)]`.  Otherwise a
    breadth-first expansion from `(goal, 1)`: a popped item with a recipe needs
    `ceil(need / output_count)` crafts, each ingredient's `count * crafts` is added to its
    total, and a craftable ingredient is pushed with that (per-use, not cumulative) amount.
    Then Kahn's topological order over the edges ingredient -> product, and one subgoal
    `{node: total}` per non-goal node with a positive total, then `{goal: 1}`.

    Deterministic order (the only change): every Python `set` of the code is replaced by an
    insertion-ordered set, so
      1. nodes are ordered by first discovery: the goal, then, as the expansion pops items,
         each item's ingredients in the order its craft action lists them (a node seen
         before keeps its first place);
      2. the Kahn queue starts with the zero-in-degree nodes in that discovery order, FIFO;
      3. a popped node releases its products in the order their edges were first added.
    `tests/test_subgoals.py` checks this against the verbatim appendix code run with such
    a set.
    """
    if goal not in recipes:
        return [(goal, 1)]
    _check_acyclic(goal, recipes)

    total_required: dict[Hashable, int] = {goal: 1}
    nodes: dict[Hashable, None] = {}  # insertion-ordered set
    edges: dict[Hashable, dict[Hashable, None]] = {}  # ingredient -> ordered set of products
    frontier = deque([(goal, 1)])
    while frontier:
        item, need = frontier.popleft()
        nodes[item] = None
        if item in recipes:
            out_qty, ingredients = recipes[item]
            if out_qty <= 0:
                raise ValueError(
                    f"craft of {item!r} writes output count {out_qty}; f_dc needs >= 1"
                )
            crafts_needed = math.ceil(need / out_qty)
            for qty, ingredient in ingredients:
                req = qty * crafts_needed
                total_required[ingredient] = total_required.get(ingredient, 0) + req
                edges.setdefault(ingredient, {})[item] = None
                nodes[ingredient] = None
                if ingredient in recipes:
                    frontier.append((ingredient, req))

    indegree = dict.fromkeys(nodes, 0)
    for products in edges.values():
        for product in products:
            indegree[product] += 1
    queue = deque(n for n in nodes if indegree[n] == 0)
    order = []
    while queue:
        node = queue.popleft()
        order.append(node)
        for product in edges.get(node, {}):
            indegree[product] -= 1
            if indegree[product] == 0:
                queue.append(product)

    subgoals = [(n, total_required[n]) for n in order if n != goal and total_required[n] > 0]
    return subgoals + [(goal, 1)]


# ---------------------------------------------------------------------------------------
# Text form (Appendix D), for fidelity
# ---------------------------------------------------------------------------------------

CRAFT_RE = re.compile(r"^craft\s+(\d+)\s+([a-z ]+?)\s+using\s+(.+)$")
GET_RE = re.compile(r"^get\s+(\d+)\s+([a-z ]+?)$")
_INGREDIENT_RE = re.compile(r"^(\d+)\s+([a-z ]+?)$")


def _parse_ingredients(text: str) -> list[tuple[int, str]]:
    """'8 terracotta, 1 black dye' -> [(8, 'terracotta'), (1, 'black dye')]; entries that do
    not read '<count> <name>' (after stripping trailing punctuation) are dropped, as in
    the appendix."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        m = _INGREDIENT_RE.match(part) or _INGREDIENT_RE.match(part.rstrip(".,;:"))
        if m:
            out.append((int(m.group(1)), m.group(2).strip()))
    return out


def parse_action_line(line: str) -> dict:
    """The appendix's `_parse_action`: a trailing ', {inventory}' is cut off, then
    `{"kind": "craft", "out_qty", "out_item", "ing"}`, `{"kind": "get", "qty", "item"}` or
    `{"kind": None}`."""
    line = line.strip()
    if ", {" in line:
        line = line[: line.index(", {")].strip()
    m = CRAFT_RE.match(line)
    if m:
        ingredients = _parse_ingredients(m.group(3).strip().rstrip("."))
        return {
            "kind": "craft",
            "out_qty": int(m.group(1)),
            "out_item": m.group(2).strip(),
            "ing": ingredients,
        }
    m = GET_RE.match(line)
    if m:
        return {"kind": "get", "qty": int(m.group(1)), "item": m.group(2).strip()}
    return {"kind": None}


def infer_subgoals_from_trajectory(goal_item: str, action_lines: Sequence[str]) -> list[dict]:
    """Appendix D's `f_dc` on text: `goal_item` a display name ('birch trapdoor'),
    `action_lines` the demonstration's actions, each optionally followed by ', {inventory}'.
    Returns `[{item: total}, ..., {goal_item: 1}]` in the deterministic order documented in
    `_appendix_subgoals`.  Every craft line counts, failed ones included (the code has no
    notion of validity); the last craft line of an item is its recipe."""
    recipes: dict[str, tuple[int, list[tuple[int, str]]]] = {}
    for line in action_lines:
        action = parse_action_line(line)
        if action["kind"] == "craft":
            recipes[action["out_item"]] = (action["out_qty"], action["ing"])
    return [{node: total} for node, total in _appendix_subgoals(goal_item, recipes)]


def subgoal_achieved(current_state: Mapping[str, int], subgoal_state: Mapping[str, int]) -> int:
    """Appendix D's `f_sg` on dicts: 1 iff every item of `subgoal_state` is held in at least
    that count."""
    for item, req_qty in subgoal_state.items():
        if current_state.get(item, 0) < req_qty:
            return 0
    return 1


# ---------------------------------------------------------------------------------------
# Completion in JAX
# ---------------------------------------------------------------------------------------


def f_sg(counts, subgoal) -> jnp.ndarray:
    """1 (True) iff `counts >= subgoal` for every item the subgoal requires (`subgoal > 0`).

    `counts` and `subgoal` are count vectors over items (last axis), e.g. `EnvState.counts`;
    leading axes broadcast.  An item present with count 0 (`get 0 x`) does not satisfy a
    requirement, as in the dict form where it counts 0.  Jittable and vmappable."""
    counts, subgoal = jnp.asarray(counts), jnp.asarray(subgoal)
    return jnp.all((subgoal <= 0) | (counts >= subgoal), axis=-1)


def f_sg_presence(counts, subgoal) -> jnp.ndarray:
    """The no-quantity rule: True iff at least one of every item the subgoal names is held."""
    counts, subgoal = jnp.asarray(counts), jnp.asarray(subgoal)
    return jnp.all((subgoal <= 0) | (counts >= 1), axis=-1)


COMPLETION_RULES: dict[str, Callable] = {"count": f_sg, "presence": f_sg_presence}


def completion_fn(rule: str) -> Callable:
    """`f_sg` for rule "count", `f_sg_presence` for "presence"."""
    if rule not in COMPLETION_RULES:
        raise ValueError(f"unknown completion rule {rule!r}; valid: {sorted(COMPLETION_RULES)}")
    return COMPLETION_RULES[rule]


def remap_counts(subgoal, permutation) -> jnp.ndarray:
    """What an agent sees of `subgoal` under an item remapping: the count of item `i` is
    shown on item `permutation[i]` (last axis).  Works on numpy and jnp arrays; jittable."""
    inverse = jnp.argsort(jnp.asarray(permutation))
    return jnp.take(jnp.asarray(subgoal), inverse, axis=-1)


def shown_to_true(decomposition: str, n_items: int) -> np.ndarray | None:
    """[I] the true item behind each item name the agents see under `decomposition`
    (`policies.manager_fn(shown_to_true=...)`), or None where names are not remapped."""
    if not decomposition.startswith("remap-"):
        return None
    return np.argsort(remap_permutation(n_items, float(decomposition.split("-", 1)[1])))


def unmap_counts(shown, permutation) -> jnp.ndarray:
    """The true subgoal behind a shown (remapped) one: the inverse of `remap_counts`; this
    is what completion must be checked on."""
    return jnp.take(jnp.asarray(shown), jnp.asarray(permutation), axis=-1)


def dense_subgoals(items, counts, n_items: int) -> jnp.ndarray:
    """Sparse subgoals (`items[..., E]`, -1 padded, with `counts[..., E]`) -> count vectors
    `[..., n_items]`; the inverse of `sparse_subgoals`.  Jittable (`n_items` static)."""
    one_hot = jax.nn.one_hot(jnp.asarray(items), n_items, dtype=jnp.int32)  # -1 -> zeros
    return jnp.sum(one_hot * jnp.asarray(counts, jnp.int32)[..., None], axis=-2)


# ---------------------------------------------------------------------------------------
# Structured trajectories
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """One demonstration as numpy arrays, padded to `T` steps (only the first `length` count).

    Fields are the env's structured `Action` fields per step (item indices in `book.items`
    order; -1 for a tag or unknown name), the step's validity, and optionally:
      * `count[T]`: the written count (get amount / written craft output).  `f_dc` reads the
        written craft output count as the text code does; without it the output count of
        the item's recipe matching the written inputs is used (the same for every task
        command).  `replay_inventory` needs it for the get amounts.
      * `counts[T + 1, n_items]`: the inventory before each step, `counts[length]` the final
        one (`replay_inventory` computes it).  Needed for boundaries and for `hand`.
    """

    goal: int
    kind: np.ndarray  # [T] ActionKind
    item: np.ndarray  # [T]
    inputs: np.ndarray  # [T, K]
    input_counts: np.ndarray  # [T, K]
    n_inputs: np.ndarray  # [T]
    valid: np.ndarray  # [T] bool
    length: int
    count: np.ndarray | None = None  # [T]
    counts: np.ndarray | None = None  # [T + 1, n_items]

    def __post_init__(self):
        def setf(name, value):
            object.__setattr__(self, name, value)

        setf("goal", int(self.goal))
        setf("length", int(self.length))
        for name in ("kind", "item", "n_inputs"):
            setf(name, np.asarray(getattr(self, name), np.int32))
        setf("valid", np.asarray(self.valid, bool))
        setf("inputs", np.asarray(self.inputs, np.int32))
        setf("input_counts", np.asarray(self.input_counts, np.int32))
        T = self.kind.shape[0] if self.kind.ndim == 1 else -1
        if T < 0:
            raise ValueError(f"kind must have shape [T], got {self.kind.shape}")
        for name in ("item", "n_inputs", "valid"):
            if getattr(self, name).shape != (T,):
                raise ValueError(f"{name} must have shape [{T}], got {getattr(self, name).shape}")
        for name in ("inputs", "input_counts"):
            shape = getattr(self, name).shape
            if len(shape) != 2 or shape[0] != T:
                raise ValueError(f"{name} must have shape [{T}, K], got {shape}")
        if self.inputs.shape != self.input_counts.shape:
            raise ValueError(
                f"inputs {self.inputs.shape} and input_counts {self.input_counts.shape} differ"
            )
        if np.any((self.n_inputs < 0) | (self.n_inputs > self.inputs.shape[1])):
            raise ValueError(f"n_inputs must lie in [0, {self.inputs.shape[1]}]")
        if not 0 <= self.length <= T:
            raise ValueError(f"length {self.length} outside [0, {T}]")
        if self.goal < 0:
            raise ValueError(f"goal must be an item index >= 0, got {self.goal}")
        if self.count is not None:
            setf("count", np.asarray(self.count, np.int32))
            if self.count.shape != (T,):
                raise ValueError(f"count must have shape [{T}], got {self.count.shape}")
        if self.counts is not None:
            setf("counts", np.asarray(self.counts, np.int32))
            if self.counts.ndim != 2 or self.counts.shape[0] < self.length + 1:
                raise ValueError(
                    f"counts must have shape [>= length + 1 = {self.length + 1}, n_items], "
                    f"got {self.counts.shape}"
                )

    @property
    def n_steps(self) -> int:
        return self.kind.shape[0]

    def states(self) -> np.ndarray:
        """`counts[: length + 1]`: s_0 .. s_length."""
        if self.counts is None:
            raise ValueError("the trajectory has no `counts` (use replay_inventory)")
        return self.counts[: self.length + 1]


def _check_goal(trajectory: Trajectory, n_items: int) -> None:
    if not 0 <= trajectory.goal < n_items:
        raise ValueError(f"goal {trajectory.goal} is not an item index (the world has {n_items})")


@dataclasses.dataclass(frozen=True)
class _CraftTables:
    """The world's recipe arrays on the host, for matching written crafts to recipes."""

    n_items: int
    n_tags: int
    item_tag: np.ndarray
    output_recipes: np.ndarray
    slot_kind: np.ndarray
    slot_index: np.ndarray
    slot_count: np.ndarray
    output_count: np.ndarray


_TABLES: dict[int, tuple[World, _CraftTables]] = {}


def _craft_tables(world: World) -> _CraftTables:
    cached = _TABLES.get(id(world))
    if cached is not None and cached[0] is world:
        return cached[1]
    tables = _CraftTables(
        n_items=world.n_items,
        n_tags=int(np.asarray(world.item_tag).max()) + 1,
        item_tag=np.asarray(world.item_tag),
        output_recipes=np.asarray(world.output_recipes),
        slot_kind=np.asarray(world.recipe_input_kind),
        slot_index=np.asarray(world.recipe_input_index),
        slot_count=np.asarray(world.recipe_input_count),
        output_count=np.asarray(world.recipe_output_count),
    )
    if len(_TABLES) >= 4:
        _TABLES.pop(next(iter(_TABLES)))
    _TABLES[id(world)] = (world, tables)  # the reference keeps id(world) from being reused
    return tables


def _match_written_craft(tables: _CraftTables, item: int, inputs, input_counts):
    """The first recipe of `item` the written inputs fit (the env's rule; a tag written as
    a tag, name index `n_items + tag`, is taken as fitting that tag's slot), or None."""
    n_items = tables.n_items
    for recipe in tables.output_recipes[item]:
        if recipe < 0:
            continue
        slots = [s for s in range(tables.slot_kind.shape[1]) if tables.slot_kind[recipe, s]]
        if len(slots) != len(inputs):
            continue
        used: set[int] = set()
        for written, amount in zip(inputs, input_counts, strict=True):
            for s in slots:
                if s in used or tables.slot_count[recipe, s] != amount:
                    continue
                kind, index = tables.slot_kind[recipe, s], tables.slot_index[recipe, s]
                if kind == SLOT_ITEM and written == index:
                    break
                if kind == SLOT_TAG and (
                    written == n_items + index
                    or (0 <= written < n_items and tables.item_tag[written] == index)
                ):
                    break
            else:
                break  # this input fits no free slot
            used.add(s)
        else:
            return int(recipe)
    return None


def f_dc(trajectory: Trajectory, world: World) -> np.ndarray:
    """Appendix D's `f_dc` on a structured trajectory: subgoal count vectors
    `[n_subgoals, n_items]` int32, one item each, the goal's `{goal: 1}` last.

    Same algorithm and order as `infer_subgoals_from_trajectory` (see `_appendix_subgoals`),
    on the crafts among the first `length` steps, failed ones included.  Nodes are the
    action's name indices: items, and tags as `n_items + tag` (a command written with a tag
    slot, "2 planks"), so the graph is the one the text code builds; a tag, having no item
    index, cannot be a count-vector subgoal and its subgoal is left out (in the text form it
    is `{'planks': n}`, which no inventory ever satisfies).  An unknown input name (-1) is a
    separate node per occurrence, also left out.  Crafts of an unknown output
    (`item == -1`) and CRAFT_BAD_INPUT actions are skipped.
    """
    tables = _craft_tables(world)
    n_items = tables.n_items
    n_names = n_items + tables.n_tags
    _check_goal(trajectory, n_items)
    width = trajectory.inputs.shape[1]
    length = trajectory.length
    # Plain lists: per-step numpy scalar access would dominate the cost of this loop.
    kinds, items = trajectory.kind[:length].tolist(), trajectory.item[:length].tolist()
    n_inputs = trajectory.n_inputs[:length].tolist()
    all_inputs = trajectory.inputs[:length].tolist()
    all_amounts = trajectory.input_counts[:length].tolist()
    written_counts = None if trajectory.count is None else trajectory.count[:length].tolist()
    recipes: dict[int, tuple[int, list[tuple[int, int]]]] = {}
    for t in range(length):
        item = items[t]
        if kinds[t] != ActionKind.CRAFT or item < 0:
            continue
        k = n_inputs[t]
        inputs, amounts = all_inputs[t][:k], all_amounts[t][:k]
        if item >= n_names or any(x >= n_names for x in inputs):
            raise ValueError(f"step {t}: craft names an index >= {n_names}, not in the world")
        match = None
        if written_counts is None and item < n_items:
            match = _match_written_craft(tables, item, inputs, amounts)
        if written_counts is not None:
            out_qty = written_counts[t]
        elif match is not None:
            out_qty = int(tables.output_count[match])
        else:
            raise ValueError(
                f"step {t}: the craft of item {item} fits none of its recipes, so without "
                "the trajectory's `count` its written output count is unknown"
            )
        ingredients = []
        for j in range(k):
            # an unknown name (-1) is its own node, as the text code keeps unknown strings apart
            node = inputs[j] if inputs[j] >= 0 else -(1 + t * width + j)
            ingredients.append((amounts[j], node))
        recipes[item] = (out_qty, ingredients)
    pairs = [(n, c) for n, c in _appendix_subgoals(trajectory.goal, recipes) if 0 <= n < n_items]
    out = np.zeros((len(pairs), n_items), np.int32)
    for row, (node, total) in enumerate(pairs):
        out[row, node] = total
    return out


def hand_subgoals(trajectory: Trajectory) -> np.ndarray:
    """The hand-engineered decomposition: the inventory after each successful craft of the
    demonstration (`[n_crafts, n_items]`); the last one holds the goal."""
    states = trajectory.states()
    _check_goal(trajectory, states.shape[1])
    steps = [
        t
        for t in range(trajectory.length)
        if trajectory.kind[t] == ActionKind.CRAFT and trajectory.valid[t]
    ]
    if not steps or states[steps[-1] + 1, trajectory.goal] < 1:
        raise ValueError(
            f"the trajectory's last successful craft does not leave goal item "
            f"{trajectory.goal} in the inventory; hand-engineered subgoals need a "
            "demonstration that crafts its goal"
        )
    return states[[t + 1 for t in steps]].astype(np.int32)


def flat_subgoals(trajectory: Trajectory, n_items: int) -> np.ndarray:
    """The non-hierarchical decomposition: `{goal: 1}` only."""
    _check_goal(trajectory, n_items)
    out = np.zeros((1, n_items), np.int32)
    out[0, trajectory.goal] = 1
    return out


def subgoal_boundaries(
    states: np.ndarray, subgoals: np.ndarray, completion: str = "count"
) -> np.ndarray:
    """The paper's `i_k` (eq. def_subtraj): for k = 1..K, the first state index `i >=
    i_{k-1}` (i_0 = 0) with `f_sg(s_i, g_k) = 1`, `states[i]` being the inventory before
    step i.  A subgoal never achieved from there gets -1, and the search for the next one
    goes on from the last achieved boundary.  `i_k == i_{k-1}` (a subgoal already held
    when the previous one is reached) gives an empty subtrajectory.  Returns `[K]` int32.
    """
    completion_fn(completion)
    states, subgoals = np.asarray(states), np.asarray(subgoals)
    boundaries = np.full(len(subgoals), -1, np.int32)
    start = 0
    for k, subgoal in enumerate(subgoals):
        (required,) = np.nonzero(subgoal > 0)  # only the named items matter
        held = states[start:, required]
        achieved = held >= 1 if completion == "presence" else held >= subgoal[required]
        hits = np.flatnonzero(achieved.all(axis=1))
        if hits.size:
            start += int(hits[0])
            boundaries[k] = start
    return boundaries


# ---------------------------------------------------------------------------------------
# Remapping
# ---------------------------------------------------------------------------------------

REMAP_SEED = 0  # the one fixed remapping of the remap-p variants


@functools.lru_cache(maxsize=32)
def _remap_permutation(n_items: int, p: float, seed: int) -> np.ndarray:
    n_remapped = round(p * n_items)
    if n_remapped == 1:
        raise ValueError(f"p = {p} remaps a single item, which cannot change its name")
    # The first n_remapped items of a random order: a random subset, in random order.
    chosen = np.asarray(jax.random.permutation(jax.random.PRNGKey(seed), n_items))[:n_remapped]
    permutation = np.arange(n_items, dtype=np.int32)
    # Each chosen item takes the next chosen one's name: one cycle, so no chosen item keeps
    # its own name and exactly `n_remapped` names change.
    permutation[chosen] = np.roll(chosen, -1)
    permutation.setflags(write=False)
    return permutation


def remap_permutation(n_items: int, p: float, seed: int = REMAP_SEED) -> np.ndarray:
    """A fixed item remapping: `round(p * n_items)` items, drawn from `seed`, each shown
    under another chosen item's name (a permutation with exactly that many non-fixed
    points); the rest unchanged.  `permutation[i]` is the item whose name item i wears."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"remapping proportion p must lie in [0, 1], got {p}")
    return _remap_permutation(int(n_items), float(p), int(seed))


# ---------------------------------------------------------------------------------------
# Decompositions behind one registry
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Decomposition:
    """A trajectory's subgoals under one variant.

    `subgoals` are the true subgoals (completion is checked on them with `completion`),
    `shown` what the agents see (equal to `subgoals` except for remap-p), `boundaries` the
    `i_k` of `subgoal_boundaries` (None when the trajectory has no `counts`)."""

    name: str
    subgoals: np.ndarray  # [K, n_items] int32
    shown: np.ndarray  # [K, n_items] int32
    completion: str  # "count" | "presence"
    boundaries: np.ndarray | None  # [K] int32, -1: not reached

    @property
    def n_subgoals(self) -> int:
        return self.subgoals.shape[0]


def _finish(name, trajectory, subgoals, completion="count", shown=None) -> Decomposition:
    boundaries = None
    if trajectory.counts is not None:
        boundaries = subgoal_boundaries(trajectory.states(), subgoals, completion)
    return Decomposition(
        name=name,
        subgoals=subgoals,
        shown=subgoals if shown is None else shown,
        completion=completion,
        boundaries=boundaries,
    )


def _llm(trajectory: Trajectory, world: World) -> Decomposition:
    return _finish("llm", trajectory, f_dc(trajectory, world))


def _hand(trajectory: Trajectory, world: World) -> Decomposition:
    if trajectory.counts is not None and trajectory.counts.shape[1] != world.n_items:
        raise ValueError(f"counts has {trajectory.counts.shape[1]} items, world {world.n_items}")
    return _finish("hand", trajectory, hand_subgoals(trajectory))


def _noqty(trajectory: Trajectory, world: World) -> Decomposition:
    types_only = (f_dc(trajectory, world) > 0).astype(np.int32)
    return _finish("noqty", trajectory, types_only, completion="presence")


def _flat(trajectory: Trajectory, world: World) -> Decomposition:
    return _finish("flat", trajectory, flat_subgoals(trajectory, world.n_items))


def _remapped(p: float) -> Callable[[Trajectory, World], Decomposition]:
    name = f"remap-{p}"

    def decomposition(trajectory: Trajectory, world: World) -> Decomposition:
        subgoals = f_dc(trajectory, world)
        permutation = remap_permutation(world.n_items, p)
        shown = subgoals[:, np.argsort(permutation)]  # remap_counts, on the host
        return _finish(name, trajectory, subgoals, shown=shown)

    decomposition.__name__ = f"remapped_{p}"
    return decomposition


DECOMPOSITIONS: dict[str, Callable[[Trajectory, World], Decomposition]] = {
    "llm": _llm,  # Appendix D's f_dc
    "hand": _hand,  # inventory after each successful craft
    "noqty": _noqty,  # f_dc item types, completion = holds >= 1 of each
    "flat": _flat,  # non-hierarchical: the goal only
    "remap-0.25": _remapped(0.25),  # f_dc shown through a fixed remapping of p of the names
    "remap-0.5": _remapped(0.5),
    "remap-1.0": _remapped(1.0),
}


def decompose(name: str, trajectory: Trajectory, world: World) -> Decomposition:
    """The `name` decomposition of `trajectory` (see `DECOMPOSITIONS`)."""
    if name not in DECOMPOSITIONS:
        raise ValueError(f"unknown decomposition {name!r}; valid: {', '.join(DECOMPOSITIONS)}")
    return DECOMPOSITIONS[name](trajectory, world)


# ---------------------------------------------------------------------------------------
# Storage helpers and replay
# ---------------------------------------------------------------------------------------


def pad_subgoals(subgoals: np.ndarray, max_subgoals: int) -> tuple[np.ndarray, int]:
    """`[K, n_items]` -> (`[max_subgoals, n_items]` zero padded, K)."""
    subgoals = np.asarray(subgoals, np.int32)
    k = subgoals.shape[0]
    if k > max_subgoals:
        raise ValueError(f"{k} subgoals do not fit max_subgoals = {max_subgoals}")
    out = np.zeros((max_subgoals, subgoals.shape[1]), np.int32)
    out[:k] = subgoals
    return out, k


def sparse_subgoals(subgoals: np.ndarray, max_entries: int) -> tuple[np.ndarray, np.ndarray]:
    """Count vectors `[K, n_items]` -> (`items[K, max_entries]` -1 padded, in item order;
    `counts[K, max_entries]`), a compact form for stored datasets (`dense_subgoals` undoes
    it)."""
    subgoals = np.asarray(subgoals, np.int32)
    items = np.full((subgoals.shape[0], max_entries), -1, np.int32)
    counts = np.zeros((subgoals.shape[0], max_entries), np.int32)
    for k, row in enumerate(subgoals):
        (nonzero,) = np.nonzero(row > 0)
        if nonzero.size > max_entries:
            raise ValueError(
                f"subgoal {k} names {nonzero.size} items, more than max_entries = {max_entries}"
            )
        items[k, : nonzero.size] = nonzero
        counts[k, : nonzero.size] = row[nonzero]
    return items, counts


@jax.jit
def _replay(world: World, goal, kind, item, count, inputs, input_counts, n_inputs, length):
    actions = action_from_fields(kind, item, count, inputs, input_counts, n_inputs)
    return replay_counts(world, goal, actions, length)


def replay_inventory(world: World, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """The true env's inventory before each step (`[T + 1, n_items]`, frozen after
    `length`) and validity (`[T]`, False after `length`), from replaying the actions with
    `scope_jax.env.core.step` (no task-command check).  Needs `trajectory.count`."""
    if trajectory.count is None:
        raise ValueError("replay needs the trajectory's `count` (get amounts)")
    counts, valid = _replay(
        world,
        jnp.int32(trajectory.goal),
        jnp.asarray(trajectory.kind),
        jnp.asarray(trajectory.item),
        jnp.asarray(trajectory.count),
        jnp.asarray(trajectory.inputs),
        jnp.asarray(trajectory.input_counts),
        jnp.asarray(trajectory.n_inputs),
        jnp.int32(trajectory.length),
    )
    return np.asarray(counts), np.asarray(valid)
