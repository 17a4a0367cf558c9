"""Suboptimal demonstrations, generated in JAX.

A demonstration is the expert planner (`scope_jax.planning.planner`), re-planned from the
current state at every step, with a random action injected instead at rate `inject_rate`:

* with probability `get_share`, a `get` of an item named in the task's commands (any input
  or output item of one of them, uniform over the distinct items; tag names are not items
  and are left out) with a count uniform in 1..`max_get_count`;
* otherwise a command of the task, uniform, executed exactly as written: a craft of the
  command's output with the command's inputs and counts, a tag slot written as the tag
  (so that input is "not an item" and the env rejects the craft, as the reference does).

Every action, valid or not, is executed in the true env (`scope_jax.env.core.step`) and
recorded with its validity and outcome.  A trajectory ends when the goal is crafted
(kept) or after `max_steps` steps (discarded: `success` False).

Layout (a `Demos` pytree): per trajectory the task (goal index, command ids), length and
success; per step, padded to `max_steps`, the structured action, whether it was injected,
the command it was executed from (injected commands only, for rendering a tag input),
validity and outcome.  Inventories are *not* stored (500K x 64 steps x 676 items would be
~87 GB even as int32 counts): `replay` recomputes every state exactly, as a `lax.scan` of
the env over the stored actions.  Narrow dtypes keep a step at 26 bytes, so 500K
trajectories at `max_steps=64` take ~0.85 GB; `Demos.actions()` / `Demos.tasks()` widen
them back to the env's int32 pytrees.

Speed.  `make_generate(config)` returns one jittable function of a PRNG key that fills a
chunk of `config.n_trajectories` trajectory slots with `config.lanes` parallel envs that
restart on a new slot as soon as their trajectory ends (no lane waits for the longest
trajectory of a batch).  Two facts keep the planner cheap:

* for tasks drawn by `sample_task` the plan tables depend on the goal only (no distractor
  outputs an item of the goal's tree or a member of one of its tags: checked on the world
  by `plans_depend_on_goal_only`), so they are prepared once per goal;
* the planner's cost grows with the square of its node capacity, and 348 of the 397 goals
  need at most 12 nodes: goals are grouped by the smallest capacity in
  `config.capacities` that holds their closure, and each group runs its own loop with
  lanes in proportion to its share of the work.

Trajectory `i` of a chunk depends only on `fold_in(key, i)` (its goal, task and every
per-step draw), not on the lane schedule, so results are bit-for-bit reproducible and do
not change with `lanes` or `capacities`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from scope_jax.env.core import reset, step
from scope_jax.env.tasks import sample_task
from scope_jax.env.types import Action, ActionKind, EnvState, StepResult, Task
from scope_jax.planning.planner import (
    PLAN_NODES,
    TaskPlan,
    plan_action,
    prepare_plan,
    slice_plan,
)
from scope_jax.world.compiled import MAX_DISTRACTORS, MAX_INPUTS, SLOT_ITEM, SLOT_TAG, World


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    n_trajectories: int = 16384  # trajectory slots filled by one call of `generate`
    max_steps: int = 64  # cap T: a trajectory that has not crafted its goal is discarded
    inject_rate: float = 0.1  # probability that a step's action is a random one
    get_share: float = 0.5  # of the random actions: `get`s (the rest: task commands)
    max_get_count: int = 4  # a random get takes a count uniform in 1..max_get_count
    lanes: int = 2048  # most parallel envs of one capacity group (groups run in turn)
    trajectories_per_lane: int = 8  # a group gets lanes for about this many each
    capacities: tuple[int, ...] = (12, 26, PLAN_NODES)  # planner node capacities (groups)
    trajectories_per_task: int = 1  # consecutive slots sharing one sampled task instance

    def __post_init__(self):
        checks = [
            ("n_trajectories", self.n_trajectories >= 1),
            ("max_steps", 1 <= self.max_steps <= 32767),
            ("inject_rate", 0.0 <= self.inject_rate <= 1.0),
            ("get_share", 0.0 <= self.get_share <= 1.0),
            ("max_get_count", 1 <= self.max_get_count <= 32767),
            ("lanes", self.lanes >= 1),
            ("trajectories_per_lane", self.trajectories_per_lane >= 1),
            ("trajectories_per_task", self.trajectories_per_task >= 1),
            ("capacities", len(self.capacities) >= 1 and min(self.capacities) >= 1),
        ]
        for name, ok in checks:
            if not ok:
                raise ValueError(f"DemoConfig.{name} is out of range: {getattr(self, name)!r}")


@struct.dataclass
class Demos:
    """Trajectories, S of them, padded to T steps (K = MAX_INPUTS, M = task width)."""

    goal_index: jnp.ndarray  # [S] int16 index into world.goals
    commands: jnp.ndarray  # [S, M] int16 task command ids, -1 padded
    n_commands: jnp.ndarray  # [S] int16
    length: jnp.ndarray  # [S] int16 steps taken
    success: jnp.ndarray  # [S] bool the goal was crafted within the cap (kept)
    kind: jnp.ndarray  # [S, T] int8 ActionKind
    item: jnp.ndarray  # [S, T] int16
    count: jnp.ndarray  # [S, T] int16
    inputs: jnp.ndarray  # [S, T, K] int16 name indices (tags: n_items + tag; -1 empty)
    input_counts: jnp.ndarray  # [S, T, K] int8
    n_inputs: jnp.ndarray  # [S, T] int8
    command: jnp.ndarray  # [S, T] int16 command id of an injected command, else -1
    injected: jnp.ndarray  # [S, T] bool a random action, not the planner's
    valid: jnp.ndarray  # [S, T] bool StepResult.valid
    outcome: jnp.ndarray  # [S, T] int8 Outcome

    @property
    def n(self) -> int:
        return self.goal_index.shape[0]

    @property
    def max_steps(self) -> int:
        return self.kind.shape[1]

    def tasks(self, world: World) -> Task:
        """The tasks as a batched env `Task` (int32)."""
        return Task(
            goal=jnp.asarray(world.goals)[jnp.asarray(self.goal_index, jnp.int32)],
            commands=jnp.asarray(self.commands, jnp.int32),
            n_commands=jnp.asarray(self.n_commands, jnp.int32),
        )

    def actions(self) -> Action:
        """The actions as a batched env `Action` (int32), leading axes [S, T]."""
        i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
        return Action(
            kind=i32(self.kind),
            item=i32(self.item),
            count=i32(self.count),
            inputs=i32(self.inputs),
            input_counts=i32(self.input_counts),
            n_inputs=i32(self.n_inputs),
            bad_input=jnp.full(self.kind.shape, -1, jnp.int32),
        )

    def step_mask(self) -> jnp.ndarray:
        """[S, T] bool: the step exists (t < length)."""
        return jnp.arange(self.max_steps)[None, :] < jnp.asarray(self.length)[:, None]

    def select(self, index) -> Demos:
        """The trajectories at `index` (an index array or a boolean mask)."""
        return jax.tree.map(lambda x: x[index], self)


# --------------------------------------------------------------------------- replay
def replay(world: World, task: Task, actions: Action) -> tuple[EnvState, StepResult]:
    """Re-execute one trajectory's actions ([T] leading axis) from `reset(world, task)`.

    Returns the state *before* each step and each step's result (the whole padded length;
    mask with the trajectory's length).  vmap it over trajectories.
    """

    def body(state, action):
        new_state, result = step(world, state, action)
        return new_state, (state, result)

    _, (states, results) = jax.lax.scan(body, reset(world, task), actions)
    return states, results


# --------------------------------------------------------------------------- planning tables
def plans_depend_on_goal_only(world: World) -> bool:
    """For every goal, no distractor of its pool outputs an item of the goal's recipe tree
    or a member of a tag that a tree recipe takes as an input.  Then the planner's choices
    for a task drawn by `sample_task` (tree + any distractors) are those for the tree
    alone."""
    recipe_command = np.asarray(world.recipe_command)
    output = np.asarray(world.recipe_output)
    kind = np.asarray(world.recipe_input_kind)
    index = np.asarray(world.recipe_input_index)
    item_tag = np.asarray(world.item_tag)
    tree = np.asarray(world.goal_tree)[:, recipe_command]  # [G, R] recipe in the tree
    pool = np.asarray(world.goal_pool)[:, recipe_command]
    goals = np.asarray(world.goals)
    n_items = item_tag.shape[0]
    for g in range(goals.shape[0]):
        rows = np.flatnonzero(tree[g])
        items = set(output[rows].tolist()) | {int(goals[g])}
        items |= set(index[rows][kind[rows] == SLOT_ITEM].tolist())
        tags = set(index[rows][kind[rows] == SLOT_TAG].tolist())
        members = set(np.flatnonzero(np.isin(item_tag, list(tags))).tolist()) if tags else set()
        named = np.zeros(n_items, bool)
        named[list(items | members)] = True
        if named[output[np.flatnonzero(pool[g])]].any():
            return False
    return True


@dataclasses.dataclass(frozen=True)
class _Group:
    capacity: int
    goals: np.ndarray  # goal indices in the group
    plans: TaskPlan  # stacked [len(goals)] at `capacity`
    lanes: int


def _goal_tree_tasks(world: World) -> Task:
    """One task per goal holding exactly its tree's commands (no distractors)."""
    draw = jax.jit(jax.vmap(lambda g: sample_task(jax.random.key(0), world, g, n_distractors=0)))
    return draw(jnp.arange(world.n_goals))


def _prepare_many(world: World, tasks: Task, capacity: int) -> TaskPlan:
    return jax.jit(jax.vmap(lambda t: prepare_plan(world, t, capacity)))(tasks)


def _groups(world: World, config: DemoConfig) -> tuple[list[_Group], np.ndarray, np.ndarray]:
    """Goals grouped by the smallest capacity that holds their plan closure; per goal its
    group and its row in the group's plan table."""
    if not plans_depend_on_goal_only(world):
        raise ValueError(
            "this world has distractors that change the planner's choices for a goal, so "
            "plans cannot be prepared once per goal; the demo generator needs that property"
        )
    capacities = sorted(set(config.capacities))
    tasks = _goal_tree_tasks(world)
    full = _prepare_many(world, tasks, capacities[-1])
    size = np.asarray(full.closure_size)
    if np.any(size > capacities[-1]):
        worst = int(np.argmax(size))
        raise ValueError(
            f"goal {worst} needs {int(size[worst])} plan nodes, more than the largest "
            f"capacity {capacities[-1]}"
        )
    if not np.all(np.asarray(full.solvable)):
        raise ValueError(f"unsolvable goals: {np.flatnonzero(~np.asarray(full.solvable))}")
    group_of = np.searchsorted(np.asarray(capacities), size)  # smallest capacity >= size
    row_of = np.zeros_like(group_of)
    # Groups run one after the other; a group gets enough lanes for about
    # `trajectories_per_lane` of its expected slots each, so that the lanes that idle
    # while the group's last trajectories finish are a small share of its work.
    counts = np.array([(group_of == c).sum() for c in range(len(capacities))])
    expected_slots = config.n_trajectories * counts / counts.sum()
    groups = []
    for c, capacity in enumerate(capacities):
        members = np.flatnonzero(group_of == c)
        if members.size == 0:
            continue
        row_of[members] = np.arange(members.size)
        plans = slice_plan(jax.tree.map(lambda x, m=members: x[m], full), capacity)
        lanes = math.ceil(expected_slots[c] / config.trajectories_per_lane)
        lanes = max(1, min(config.lanes, lanes))
        groups.append(_Group(capacity, members, plans, lanes))
    # Re-index groups densely (empty capacities dropped).
    dense = {int(c): k for k, c in enumerate(sorted(set(group_of.tolist())))}
    group_of = np.array([dense[int(c)] for c in group_of])
    return groups, group_of, row_of


def _named_items_bound(world: World) -> int:
    """An upper bound on the distinct items named by one sampled task's commands: the
    goal's tree plus its `MAX_DISTRACTORS` distractors that name the most items."""
    recipe_command = np.asarray(world.recipe_command)
    command_recipe = np.asarray(world.command_recipe)
    output = np.asarray(world.recipe_output)
    kind = np.asarray(world.recipe_input_kind)
    index = np.asarray(world.recipe_input_index)
    per_command = 1 + (kind[command_recipe] == SLOT_ITEM).sum(1)  # [C] names per command
    bound = 0
    for g in range(world.n_goals):
        rows = np.flatnonzero(np.asarray(world.goal_tree)[g][recipe_command])
        items = set(output[rows].tolist()) | set(index[rows][kind[rows] == SLOT_ITEM].tolist())
        pool = np.sort(per_command[np.asarray(world.goal_pool)[g]])[::-1][:MAX_DISTRACTORS]
        bound = max(bound, len(items) + int(pool.sum()))
    return int(-(-bound // 8) * 8)


def _named_items(world: World, task: Task, width: int):
    """The distinct items named by the task's commands, ascending, padded with 0; and how
    many there are."""
    m = task.commands.shape[0]
    valid = (jnp.arange(m) < task.n_commands) & (task.commands >= 0)
    recipe = world.command_recipe[jnp.maximum(task.commands, 0)]
    slot_items = jnp.where(
        (world.recipe_input_kind[recipe] == SLOT_ITEM) & valid[:, None],
        world.recipe_input_index[recipe],
        world.n_items,
    )
    outputs = jnp.where(valid, world.recipe_output[recipe], world.n_items)
    mask = jnp.zeros(world.n_items + 1, bool).at[slot_items].set(True).at[outputs].set(True)
    mask = mask[: world.n_items]
    (items,) = jnp.nonzero(mask, size=width, fill_value=0)
    return items.astype(jnp.int32), mask.sum().astype(jnp.int32)


def _command_action(world: World, command) -> Action:
    """A task command executed exactly as written: a tag input is written as the tag (name
    index n_items + tag), which the env never finds in the inventory."""
    recipe = world.command_recipe[command]
    kinds = world.recipe_input_kind[recipe]
    index = world.recipe_input_index[recipe]
    return Action(
        kind=jnp.int32(ActionKind.CRAFT),
        item=world.recipe_output[recipe],
        count=world.recipe_output_count[recipe],
        inputs=jnp.select(
            [kinds == SLOT_ITEM, kinds == SLOT_TAG], [index, world.n_items + index], -1
        ),
        input_counts=jnp.where(kinds != 0, world.recipe_input_count[recipe], 0),
        n_inputs=(kinds != 0).sum().astype(jnp.int32),
        bad_input=jnp.int32(-1),
    )


# --------------------------------------------------------------------------- generation
_STEP_FIELDS = {  # name -> (dtype, trailing shape)
    "kind": (jnp.int8, ()),
    "item": (jnp.int16, ()),
    "count": (jnp.int16, ()),
    "inputs": (jnp.int16, (MAX_INPUTS,)),
    "input_counts": (jnp.int8, (MAX_INPUTS,)),
    "n_inputs": (jnp.int8, ()),
    "command": (jnp.int16, ()),
    "injected": (jnp.bool_, ()),
    "valid": (jnp.bool_, ()),
    "outcome": (jnp.int8, ()),
}


def make_generate(config: DemoConfig, world: World | None = None):
    """A jittable `generate(key) -> Demos` filling `config.n_trajectories` slots (kept
    ones have `success`).  Everything task-independent is prepared here, once."""
    if world is None:
        from scope_jax.world.compiled import default_world

        world = default_world()
    groups, group_of, row_of = _groups(world, config)
    named_width = _named_items_bound(world)
    n_slots, cap_t = config.n_trajectories, config.max_steps
    group_of_goal = jnp.asarray(group_of, jnp.int32)
    row_of_goal = jnp.asarray(row_of, jnp.int32)

    per_task = config.trajectories_per_task
    n_tasks = -(-n_slots // per_task)

    def generate(key: jax.Array) -> Demos:
        # Slot s runs task s // per_task with its own step draws; both keys are folds of
        # `key` by index, so a slot does not depend on the chunk size or the lanes.
        key_tasks, key_steps = jax.random.split(key)

        def draw_task(j):
            k_goal, k_task = jax.random.split(jax.random.fold_in(key_tasks, j))
            goal_index = jax.random.randint(k_goal, (), 0, world.n_goals)
            return goal_index, sample_task(k_task, world, goal_index)

        task_goal, task_table = jax.vmap(draw_task)(jnp.arange(n_tasks))
        named, n_named = jax.vmap(lambda t: _named_items(world, t, named_width))(task_table)
        task_of_slot = jnp.arange(n_slots) // per_task
        goal_index = task_goal[task_of_slot]
        tasks = jax.tree.map(lambda x: x[task_of_slot], task_table)
        named, n_named = named[task_of_slot], n_named[task_of_slot]
        step_keys = jax.vmap(lambda s: jax.random.fold_in(key_steps, s))(jnp.arange(n_slots))

        buffers = {
            name: jnp.zeros((n_slots + 1, cap_t, *shape), dtype)
            for name, (dtype, shape) in _STEP_FIELDS.items()
        }
        length = jnp.zeros(n_slots + 1, jnp.int16)
        success = jnp.zeros(n_slots + 1, bool)

        slot_group = group_of_goal[goal_index]
        order = jnp.argsort(slot_group, stable=True).astype(jnp.int32)  # slots by group
        group_sizes = jnp.bincount(slot_group, length=len(groups))
        group_start = jnp.cumsum(group_sizes) - group_sizes

        carry = (buffers, length, success)
        for g, group in enumerate(groups):
            carry = _run_group(
                world, config, group, carry, order, group_start[g], group_sizes[g],
                goal_index, row_of_goal, tasks, named, n_named, step_keys,
            )  # fmt: skip
        buffers, length, success = carry
        return Demos(
            goal_index=goal_index.astype(jnp.int16),
            commands=tasks.commands.astype(jnp.int16),
            n_commands=tasks.n_commands.astype(jnp.int16),
            length=length[:n_slots],
            success=success[:n_slots],
            **{name: buf[:n_slots] for name, buf in buffers.items()},
        )

    return generate


def _run_group(
    world, config, group, carry, order, start, size, goal_index, row_of_goal, tasks, named,
    n_named, step_keys,
):  # fmt: skip
    """Run one capacity group's slots to completion with `group.lanes` restarting envs."""
    n_slots, cap_t, lanes = config.n_trajectories, config.max_steps, group.lanes
    idle = jnp.int32(n_slots)  # a lane without a slot writes to the trash row

    def slot_at(position):
        return jnp.where(position < size, order[jnp.minimum(start + position, n_slots - 1)], idle)

    def fresh(slot):
        """The lane state for starting `slot` (anything for an idle lane)."""
        safe = jnp.minimum(slot, n_slots - 1)
        task = jax.tree.map(lambda x: x[safe], tasks)
        plan = jax.tree.map(lambda x: x[row_of_goal[goal_index[safe]]], group.plans)
        return reset(world, task), plan

    def lane_step(slot, t, state, plan):
        k = jax.random.fold_in(step_keys[jnp.minimum(slot, n_slots - 1)], t)
        u = jax.random.uniform(k, (4,))
        safe = jnp.minimum(slot, n_slots - 1)
        planned = plan_action(world, plan, state)
        n_cmd = jnp.maximum(state.task.n_commands, 1)
        command = state.task.commands[jnp.minimum((u[2] * n_cmd).astype(jnp.int32), n_cmd - 1)]
        n_item = jnp.maximum(n_named[safe], 1)
        get_item = named[safe][jnp.minimum((u[2] * n_item).astype(jnp.int32), n_item - 1)]
        get_count = 1 + jnp.minimum(
            (u[3] * config.max_get_count).astype(jnp.int32), config.max_get_count - 1
        )
        random_get = Action.make(ActionKind.GET).replace(item=get_item, count=get_count)
        random_craft = _command_action(world, command)
        injected = u[0] < config.inject_rate
        is_get = u[1] < config.get_share
        random_action = jax.tree.map(lambda a, b: jnp.where(is_get, a, b), random_get, random_craft)
        action = jax.tree.map(lambda a, b: jnp.where(injected, a, b), random_action, planned)
        new_state, result = step(world, state, action)
        record = {
            "kind": action.kind,
            "item": action.item,
            "count": action.count,
            "inputs": action.inputs,
            "input_counts": action.input_counts,
            "n_inputs": action.n_inputs,
            "command": jnp.where(injected & ~is_get, command, -1),
            "injected": injected,
            "valid": result.valid,
            "outcome": result.outcome,
        }
        return new_state, record

    def cond(loop):
        return jnp.any(loop[0] < idle)

    def body(loop):
        slots, t, states, plans, next_position, (buffers, length, success) = loop
        new_states, record = jax.vmap(lane_step)(slots, t, states, plans)
        buffers = {
            name: buf.at[slots, t].set(record[name].astype(buf.dtype))
            for name, buf in buffers.items()
        }
        active = slots < idle
        finished = active & (new_states.done | (t + 1 >= cap_t))
        end_slot = jnp.where(finished, slots, idle)
        length = length.at[end_slot].set((t + 1).astype(length.dtype))
        success = success.at[end_slot].set(new_states.done)
        # Finished lanes take the next slots of the group, in lane order.
        rank = jnp.cumsum(finished) - 1
        new_slots = jax.vmap(slot_at)(next_position + rank)
        slots = jnp.where(finished, new_slots, slots)
        next_position = next_position + finished.sum()
        starts, start_plans = jax.vmap(fresh)(slots)
        pick = lambda a, b: jnp.where(  # noqa: E731
            finished.reshape(finished.shape + (1,) * (a.ndim - 1)), a, b
        )
        states = jax.tree.map(pick, starts, new_states)
        plans = jax.tree.map(pick, start_plans, plans)
        t = jnp.where(finished | ~active, 0, t + 1)
        return slots, t, states, plans, next_position, (buffers, length, success)

    slots = jax.vmap(slot_at)(jnp.arange(lanes))
    states, plans = jax.vmap(fresh)(slots)
    loop = (slots, jnp.zeros(lanes, jnp.int32), states, plans, jnp.int32(lanes), carry)
    return jax.lax.while_loop(cond, body, loop)[-1]


# --------------------------------------------------------------------------- datasets
def generate_dataset(config: DemoConfig, key: jax.Array, n: int, world: World | None = None):
    """`n` kept trajectories as numpy arrays, from successive chunks `fold_in(key, i)`;
    returns (demos, stats) with stats the number of trajectories started and discarded."""
    generate = jax.jit(make_generate(config, world))
    parts, kept, started, chunk = [], 0, 0, 0
    while kept < n:
        demos = jax.device_get(generate(jax.random.fold_in(key, chunk)))
        ok = np.asarray(demos.success)
        started += ok.size
        parts.append(jax.tree.map(lambda x, m=ok: np.asarray(x)[m], demos))
        kept += int(ok.sum())
        chunk += 1
        if chunk > 4 and kept == 0:
            raise RuntimeError("no trajectory reached its goal: check the config")
    demos = jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *parts)
    return demos, {"started": started, "discarded": started - kept, "chunks": chunk}


def demo_stats(demos: Demos) -> dict:
    """Shares over the existing steps of the given trajectories."""
    mask = np.asarray(demos.step_mask())
    steps = int(mask.sum())
    injected = np.asarray(demos.injected) & mask
    invalid = ~np.asarray(demos.valid) & mask
    length = np.asarray(demos.length)
    return {
        "trajectories": int(demos.n),
        "steps": steps,
        "injected_share": float(injected.sum() / max(steps, 1)),
        "invalid_share": float(invalid.sum() / max(steps, 1)),
        "invalid_share_of_injected": float((invalid & injected).sum() / max(injected.sum(), 1)),
        "length_mean": float(length.mean()) if length.size else 0.0,
        "length_max": int(length.max()) if length.size else 0,
        "success_share": float(np.asarray(demos.success).mean()) if length.size else 0.0,
    }


def instance_rows(goal, commands, width: int | None = None) -> np.ndarray:
    """[N, 1 + width] int32: each task instance as one row, its goal (index or item, one
    kind within a comparison) then its commands as a set (ascending, -1 pads first), so
    that two tasks are one instance exactly when their rows are equal: neither the order
    a task lists its commands in nor the width of its table (padded to `width`, default
    its own) makes another instance."""
    commands = np.asarray(commands).astype(np.int32)
    width = commands.shape[1] if width is None else width
    if commands.shape[1] > width:
        raise ValueError(f"a command table of width {commands.shape[1]} is wider than {width}")
    pad = np.full((commands.shape[0], width - commands.shape[1]), -1, np.int32)
    commands = np.sort(np.concatenate([pad, commands], 1), axis=1)
    return np.concatenate([np.asarray(goal).astype(np.int32).reshape(-1, 1), commands], 1)


def task_instance_ids(demos: Demos) -> np.ndarray:
    """[S] int: trajectories with the same goal and the same *set* of commands share an id
    (`instance_rows`: the order in which a task lists its commands does not make another
    instance)."""
    rows = instance_rows(demos.goal_index, demos.commands)
    _, ids = np.unique(rows, axis=0, return_inverse=True)
    return ids.reshape(-1)


def split_by_task(demos: Demos, key: jax.Array, n_valid: int, n_test: int) -> dict[str, np.ndarray]:
    """Trajectory indices of a train / valid / test split by task instance, the held-out
    splits counted in distinct instances: instances are shuffled by `key`; test takes the
    first `n_test` of them, valid the next `n_valid`, each with one trajectory per instance
    (its first); train takes every trajectory of the rest.  `dropped` lists the other
    trajectories of the held-out instances, which are in no split (an instance is never
    in two).

    Why instances and one trajectory each: a goal whose recipe tree has no alternatives and
    no distractors has a single instance, so every trajectory of it is a copy of one game
    (111 of the 397 goals, about 55 copies each in a 22,000-trajectory dataset).  Filling
    the held-out splits by trajectories let six such instances take a third of a
    1,000-game test split, all with goals the train split never has; one game per
    distinct instance makes a test split of `n_test` different games."""
    ids = task_instance_ids(demos)
    n_instances = int(ids.max()) + 1 if ids.size else 0
    if n_valid + n_test > 0 and n_valid + n_test >= n_instances:
        raise ValueError(
            f"n_valid + n_test = {n_valid + n_test} task instances leave none of the "
            f"{n_instances} distinct ones for training"
        )
    order = np.asarray(jax.random.permutation(key, n_instances))
    split = np.zeros(n_instances, np.int8)  # 0 train, 1 valid, 2 test
    split[order[:n_test]] = 2
    split[order[n_test : n_test + n_valid]] = 1
    # The first trajectory of each instance (ids are 0..n-1, each present).
    first = np.zeros(ids.size, bool)
    first[np.unique(ids, return_index=True)[1]] = True
    per_trajectory = split[ids]
    return {
        "train": np.flatnonzero(per_trajectory == 0),
        "valid": np.flatnonzero((per_trajectory == 1) & first),
        "test": np.flatnonzero((per_trajectory == 2) & first),
        "dropped": np.flatnonzero((per_trajectory > 0) & ~first),
    }
