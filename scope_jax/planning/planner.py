"""The expert planner: from any state of a task, the next action of a plan
that uses only the task's crafting commands, re-planned from the current inventory.

Everything is a pure JAX function over arrays (jit / vmap / `lax.scan` friendly).  It works
in two stages, so that a rollout pays for the task-dependent part once:

1. `prepare_plan(world, task) -> TaskPlan` (once per task).  Among the task's commands it
   chooses one recipe per item and builds the small graph the plan lives in:

   * **cost** of an item = the number of actions needed to make one unit from nothing,
     counting one action per `get` and per craft and ignoring sharing (a gettable item
     costs 1; a craft costs 1 + the costs of its slots; a tag costs its cheapest member);
   * **chosen recipe** of an item = its available recipe of lowest cost, ties broken by
     the reference's recipe order (= lowest command id).  An item with no available
     recipe whose inputs can all be obtained is unobtainable;
   * the **closure**: the goal, the slots of each chosen recipe, and for a tag every
     obtainable member (so that a member already held can be preferred).  It is stored
     as `capacity` (default `PLAN_NODES`) local nodes ordered by (longest distance from
     the goal, node id), goal first, with the count-weighted parent -> child matrix of
     the chosen recipes.

2. `plan_action(world, plan, state) -> Action` (every step).  Requirements are expanded
   from {goal: 1} minus what is held, through the chosen recipes with ceil division by
   the output counts, aggregated over all uses of an item.  The expansion is one pass
   over the local nodes in their order (every parent precedes its children), O(N^2) for
   N local nodes, which is why the node capacity is a parameter.  A **tag** slot resolves
   to one member for the whole plan: a member already held in at least the tag's total
   requirement, else the member held in the largest amount, ties broken by the static
   preference (lowest cost, then lowest command id).  Members are compared by what is
   held of them, not of their ingredients.  The next action is

   * a craft whose recipe inputs are all held (the deepest such node first: the longest
     distance from the goal, then local order), written exactly as the recipe matches it
     (slots in recipe order, a tag slot as the chosen member with the slot's count,
     `item` = the output, `count` = the recipe's output count);
   * else a `get` of the deepest base item still missing, with its whole aggregated
     missing amount;
   * else (no plan: the goal is unobtainable from the task's commands, or the task is
     done) `inventory`, a valid action that changes nothing.

   It always makes progress: the deepest node with a positive requirement is either a base
   item (a `get`) or a craft whose children all have zero deficit, hence are held.

`rollout_plan` runs the planner in the true env from `reset`; `action_to_text` renders a
structured action as the reference's action string.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from scope_jax.env.core import reset, step
from scope_jax.env.types import Action, ActionKind, EnvState, StepResult, Task
from scope_jax.world.compiled import MAX_INPUTS, SLOT_EMPTY, SLOT_ITEM, SLOT_TAG, World
from scope_jax.world.recipes import RecipeBook, display_name

PLAN_NODES = 48  # local nodes of a task's closure (measured max: 44, painting)
PLAN_DEPTH = 8  # relaxation rounds; must exceed the longest item/tag chain (7 in this world)
UNOBTAINABLE = 1 << 20  # cost of an item that cannot be made from the task's commands

NODE_PAD, NODE_BASE, NODE_CRAFT, NODE_TAG = 0, 1, 2, 3


@struct.dataclass
class TaskPlan:
    """The task-dependent planning tables. N = PLAN_NODES local nodes, K = MAX_INPUTS.

    A node is an item (global id = item index) or a tag (global id = n_items + tag index).
    """

    node: jnp.ndarray  # [N] int32 global node id, -1 for padding
    kind: jnp.ndarray  # [N] int32 NODE_PAD / NODE_BASE / NODE_CRAFT / NODE_TAG
    item: jnp.ndarray  # [N] int32 item index of an item node, -1 otherwise
    recipe: jnp.ndarray  # [N] int32 chosen recipe of a craft node, -1 otherwise
    out_count: jnp.ndarray  # [N] int32 the chosen recipe's output count (1 otherwise)
    depth: jnp.ndarray  # [N] int32 longest distance from the goal (node 0)
    slot_child: jnp.ndarray  # [N, K] int32 local node of each recipe slot, -1 if empty
    slot_count: jnp.ndarray  # [N, K] int32
    weight: jnp.ndarray  # [N, N] int32 slot counts of the chosen recipe, parent -> child
    member: jnp.ndarray  # [N, N] bool tag node -> its obtainable member nodes
    preference: jnp.ndarray  # [N] int32 rank of a member among local nodes (lower first)
    closure_size: jnp.ndarray  # [] int32 (may exceed N: see `overflow`)
    overflow: jnp.ndarray  # [] bool the closure did not fit in PLAN_NODES
    solvable: jnp.ndarray  # [] bool the goal can be made from the task's commands


def _task_recipes(world: World, task: Task):
    """The task's commands as recipes, with a validity mask ([M] each)."""
    m = task.commands.shape[0]
    valid = (jnp.arange(m) < task.n_commands) & (task.commands >= 0)
    command = jnp.maximum(task.commands, 0)
    recipe = world.command_recipe[command]
    return command, recipe, valid


def prepare_plan(world: World, task: Task, capacity: int = PLAN_NODES) -> TaskPlan:
    """Choose the recipes and build the local graph of `task` (see the module doc)."""
    # Tag indices are bounded by the item count (23 tags, 676 items here), which keeps the
    # shapes static without a tag-count field on World (and lets `world` be traced).
    n_items = n_tags = world.item_tag.shape[0]
    n_global = n_items + n_tags
    n_cmd = world.n_commands
    command, recipe, valid = _task_recipes(world, task)
    out = world.recipe_output[recipe]  # [M]
    kinds = world.recipe_input_kind[recipe]  # [M, K]
    index = jnp.maximum(world.recipe_input_index[recipe], 0)
    out_tag = world.item_tag[out]
    base_cost = jnp.where(world.gettable, 1, UNOBTAINABLE).astype(jnp.int32)

    # --- costs (Bellman-Ford style relaxation, PLAN_DEPTH rounds suffice on a DAG)
    def relax(_, costs):
        cost_item, cost_tag = costs
        slot_cost = jnp.select(
            [kinds == SLOT_ITEM, kinds == SLOT_TAG], [cost_item[index], cost_tag[index]], 0
        )
        cmd_cost = jnp.minimum(1 + slot_cost.sum(1), UNOBTAINABLE)
        cmd_cost = jnp.where(valid, cmd_cost, UNOBTAINABLE)
        cost_item = base_cost.at[out].min(cmd_cost)
        cost_tag = jnp.full(n_tags, UNOBTAINABLE, jnp.int32)
        cost_tag = cost_tag.at[jnp.where(out_tag >= 0, out_tag, n_tags)].min(cmd_cost, mode="drop")
        return cost_item, cost_tag

    cost_item, cost_tag = jax.lax.fori_loop(
        0, PLAN_DEPTH, relax, (base_cost, jnp.full(n_tags, UNOBTAINABLE, jnp.int32))
    )
    slot_cost = jnp.select(
        [kinds == SLOT_ITEM, kinds == SLOT_TAG], [cost_item[index], cost_tag[index]], 0
    )
    cmd_cost = jnp.where(valid, jnp.minimum(1 + slot_cost.sum(1), UNOBTAINABLE), UNOBTAINABLE)
    obtainable_cmd = cmd_cost < UNOBTAINABLE
    # Lowest cost, then lowest command id (the reference's recipe order).
    cmd_key = jnp.where(obtainable_cmd, cmd_cost * n_cmd + command, UNOBTAINABLE * n_cmd)
    best_key = jnp.full(n_items, UNOBTAINABLE * n_cmd, jnp.int32).at[out].min(cmd_key)
    chosen_cmd = obtainable_cmd & (best_key[out] == cmd_key)  # [M]
    obtainable_item = cost_item < UNOBTAINABLE
    # Static member preference: gettable members (cost 1) first, then by key.
    item_pref = jnp.where(world.gettable, 0, best_key)

    # --- the closure and each node's longest distance from the goal
    child_node = jnp.where(kinds == SLOT_TAG, n_items + index, index)  # [M, K]
    child_node = jnp.where(kinds == SLOT_EMPTY, n_global, child_node)
    member_tag_node = jnp.where(world.item_tag >= 0, n_items + world.item_tag, n_global)
    is_member = (world.item_tag >= 0) & obtainable_item

    def spread(_, dist):
        parent = jnp.where(chosen_cmd, dist[out], -1)[:, None]  # [M, 1]
        reach = jnp.broadcast_to(jnp.where(parent >= 0, parent + 1, -1), child_node.shape)
        dist = dist.at[child_node].max(reach, mode="drop")
        from_tag = jnp.where(is_member, dist[jnp.minimum(member_tag_node, n_global - 1)], -1)
        from_tag = jnp.where(member_tag_node < n_global, from_tag, -1)
        dist = dist.at[:n_items].max(jnp.where(from_tag >= 0, from_tag + 1, -1))
        return dist

    dist0 = jnp.full(n_global, -1, jnp.int32).at[task.goal].set(0)
    dist = jax.lax.fori_loop(0, PLAN_DEPTH, spread, dist0)
    in_closure = dist >= 0
    n_closure = in_closure.sum().astype(jnp.int32)
    order_key = jnp.where(in_closure, dist * n_global + jnp.arange(n_global), -1)
    # The `capacity` smallest keys, ascending: goal (dist 0) first.
    scores = jnp.where(in_closure, -order_key, jnp.iinfo(jnp.int32).min)
    if n_global < capacity:  # a recipe book smaller than the plan: pad, masked below
        scores = jnp.pad(scores, (0, capacity - n_global), constant_values=jnp.iinfo(jnp.int32).min)
    neg_top, node = jax.lax.top_k(scores, capacity)
    local_valid = jnp.arange(capacity) < n_closure
    node = jnp.where(local_valid, node, -1).astype(jnp.int32)
    del neg_top

    # --- local tables
    local_of = jnp.full(n_global + 1, -1, jnp.int32)
    local_of = local_of.at[jnp.where(local_valid, node, n_global)].set(
        jnp.arange(capacity, dtype=jnp.int32)
    )
    local_of = local_of.at[n_global].set(-1)
    safe_node = jnp.maximum(node, 0)
    is_item_node = local_valid & (node < n_items)
    is_tag_node = local_valid & (node >= n_items)
    item = jnp.where(is_item_node, node, -1)
    safe_item = jnp.minimum(jnp.maximum(item, 0), n_items - 1)
    item_key = best_key[safe_item]
    has_recipe = is_item_node & (item_key < UNOBTAINABLE * n_cmd)
    is_base = is_item_node & ~has_recipe & world.gettable[safe_item]
    kind = jnp.select(
        [has_recipe, is_base, is_tag_node], [NODE_CRAFT, NODE_BASE, NODE_TAG], NODE_PAD
    )
    node_recipe = jnp.where(has_recipe, world.command_recipe[item_key % n_cmd], -1)
    safe_recipe = jnp.maximum(node_recipe, 0)
    out_count = jnp.where(has_recipe, world.recipe_output_count[safe_recipe], 1)
    r_kind = jnp.where(has_recipe[:, None], world.recipe_input_kind[safe_recipe], SLOT_EMPTY)
    r_index = jnp.maximum(world.recipe_input_index[safe_recipe], 0)
    r_global = jnp.select(
        [r_kind == SLOT_ITEM, r_kind == SLOT_TAG], [r_index, n_items + r_index], n_global
    )
    slot_child = local_of[r_global]
    slot_count = jnp.where(slot_child >= 0, world.recipe_input_count[safe_recipe], 0)
    onehot = slot_child[:, :, None] == jnp.arange(capacity)[None, None, :]
    weight = (onehot * slot_count[:, :, None]).sum(1).astype(jnp.int32)
    node_tag = jnp.where(is_tag_node, safe_node - n_items, -1)
    member = (
        is_tag_node[:, None]
        & is_item_node[None, :]
        & (world.item_tag[safe_item][None, :] == node_tag[:, None])
        & obtainable_item[safe_item][None, :]
    )
    pref_key = jnp.where(is_item_node, item_pref[safe_item], jnp.iinfo(jnp.int32).max)
    preference = jnp.argsort(jnp.argsort(pref_key, stable=True), stable=True).astype(jnp.int32)

    return TaskPlan(
        node=node,
        kind=kind.astype(jnp.int32),
        item=item.astype(jnp.int32),
        recipe=node_recipe.astype(jnp.int32),
        out_count=out_count.astype(jnp.int32),
        depth=jnp.where(local_valid, dist[safe_node], -1).astype(jnp.int32),
        slot_child=slot_child.astype(jnp.int32),
        slot_count=slot_count.astype(jnp.int32),
        weight=weight,
        member=member,
        preference=preference,
        closure_size=n_closure,
        overflow=n_closure > capacity,
        solvable=obtainable_item[task.goal],
    )


@struct.dataclass
class Expansion:
    """The requirements of the plan from one inventory ([N] each)."""

    held: jnp.ndarray  # what the inventory holds of each item node
    need: jnp.ndarray  # aggregated requirement
    deficit: jnp.ndarray  # max(need - held, 0); the goal always 1; a tag its need
    crafts: jnp.ndarray  # crafts still to do at each craft node
    choice: jnp.ndarray  # chosen member node of each tag node (-1 otherwise)


def expand(plan: TaskPlan, state: EnvState, root_need=None) -> Expansion:
    """Requirements from {goal: 1} minus what `state` holds, through the chosen recipes.

    The goal is required once more whether held or not (the task ends only when it is
    crafted). `root_need` (optional, an int) requires that many of the plan's root item
    instead, counted against what is held like any other item: for plans whose root is
    an item the agent wants to hold, not the task's goal (`steps_to_hold`).

    One pass over the local nodes in their order: every parent precedes its children
    (a child's longest distance from the goal exceeds its parent's), so when node j is
    reached everything that requires it has already pushed its requirement into
    `pushed[j]`.  O(N^2) per inventory, N = PLAN_NODES.
    """
    n = plan.node.shape[0]
    local = jnp.arange(n)
    is_item = plan.item >= 0
    held = jnp.where(is_item, state.counts[jnp.maximum(plan.item, 0)], 0).astype(jnp.int32)
    held = jnp.maximum(held, 0)
    held_capped = jnp.minimum(held, (1 << 10) - 1)
    static_rank = n - plan.preference

    def visit(j, carry):
        pushed, need, deficit, crafts, choice = carry
        kind = plan.kind[j]
        is_tag, is_craft = kind == NODE_TAG, kind == NODE_CRAFT
        need_j = jnp.where(j == 0, 1 if root_need is None else root_need, pushed[j])
        deficit_j = jnp.where(is_tag, need_j, jnp.maximum(need_j - held[j], 0))
        if root_need is None:  # the goal must be crafted, held or not
            deficit_j = jnp.where(j == 0, 1, deficit_j)
        out = plan.out_count[j]
        crafts_j = jnp.where(is_craft, (deficit_j + out - 1) // out, 0)
        # A tag: held in full, then most held, then the static preference.
        members = plan.member[j]
        score = (held >= need_j).astype(jnp.int32) * (1 << 24) + held_capped * (1 << 12)
        score = jnp.where(members, score + static_rank, -1)
        pick = jnp.argmax(score)
        has_pick = is_tag & jnp.any(members)
        push = jnp.where(
            is_tag,
            jnp.where(has_pick & (local == pick), deficit_j, 0),
            crafts_j * plan.weight[j],
        )
        return (
            pushed + push,
            need.at[j].set(need_j),
            deficit.at[j].set(deficit_j),
            crafts.at[j].set(crafts_j),
            choice.at[j].set(jnp.where(has_pick, pick, -1)),
        )

    zeros = jnp.zeros(n, jnp.int32)
    _, need, deficit, crafts, choice = jax.lax.fori_loop(
        0, n, visit, (zeros, zeros, zeros, zeros, jnp.full(n, -1, jnp.int32))
    )
    valid = plan.kind != NODE_PAD
    return Expansion(
        held=held,
        need=jnp.where(valid, need, 0),
        deficit=jnp.where(valid, deficit, 0),
        crafts=crafts,
        choice=choice.astype(jnp.int32),
    )


def plan_action(world: World, plan: TaskPlan, state: EnvState, width: int = MAX_INPUTS,
                root_need=None) -> Action:  # fmt: skip
    """The planner's next action from `state`, given the task's prepared plan (`root_need`:
    as in `expand`)."""
    n = plan.node.shape[0]
    ex = expand(plan, state, root_need)
    local = jnp.arange(n)
    # A tag node "holds" what its chosen member holds; slots resolve through it.
    resolved = jnp.where(ex.choice >= 0, ex.choice, local)  # [N] node that fills a slot
    slot_valid = plan.slot_child >= 0
    slot_node = resolved[jnp.maximum(plan.slot_child, 0)]  # [N, K]
    slot_held = ex.held[slot_node]
    ready = jnp.all(~slot_valid | (slot_held >= plan.slot_count), axis=1)
    executable = (plan.kind == NODE_CRAFT) & (ex.crafts > 0) & ready
    deepest = plan.depth * n + (n - 1 - local)  # deepest first, then local order
    craft_at = jnp.argmax(jnp.where(executable, deepest, -1))
    missing = (plan.kind == NODE_BASE) & (ex.deficit > 0)
    get_at = jnp.argmax(jnp.where(missing, deepest, -1))

    slot_item = jnp.where(slot_valid, plan.item[slot_node], -1)[craft_at]
    slot_count = plan.slot_count[craft_at]
    n_inputs = slot_valid[craft_at].sum().astype(jnp.int32)
    pad = width - slot_item.shape[0]
    if pad < 0:
        raise ValueError(f"action width {width} is below the recipe width {slot_item.shape[0]}")
    inputs = jnp.concatenate([slot_item, jnp.full(pad, -1, jnp.int32)])
    input_counts = jnp.concatenate([slot_count, jnp.zeros(pad, jnp.int32)])

    do_craft = jnp.any(executable)
    do_get = ~do_craft & jnp.any(missing)
    kind = jnp.select([do_craft, do_get], [ActionKind.CRAFT, ActionKind.GET], ActionKind.INVENTORY)
    return Action(
        kind=kind.astype(jnp.int32),
        item=jnp.select([do_craft, do_get], [plan.item[craft_at], plan.item[get_at]], -1).astype(
            jnp.int32
        ),
        count=jnp.select(
            [do_craft, do_get], [plan.out_count[craft_at], ex.deficit[get_at]], 0
        ).astype(jnp.int32),
        inputs=jnp.where(do_craft, inputs, -1).astype(jnp.int32),
        input_counts=jnp.where(do_craft, input_counts, 0).astype(jnp.int32),
        n_inputs=jnp.where(do_craft, n_inputs, 0).astype(jnp.int32),
        bad_input=jnp.int32(-1),
    )


def plan_next_action(world: World, state: EnvState) -> Action:
    """The planner's next action from `state` (prepares the task's plan on each call;
    use `prepare_plan` + `plan_action` to prepare it once per task)."""
    return plan_action(world, prepare_plan(world, state.task), state)


@struct.dataclass
class PlanRollout:
    """`rollout_plan` output. Leading axis of `actions` / `results` / `active`: steps."""

    actions: Action
    results: StepResult
    active: jnp.ndarray  # [S] bool: the step was taken (the goal was not crafted before)
    solved: jnp.ndarray  # [] bool: the goal was crafted within max_steps
    length: jnp.ndarray  # [] int32: steps taken
    final_state: EnvState


def rollout_plan(world: World, task: Task, max_steps: int) -> PlanRollout:
    """Run the planner in the true env from `reset(world, task)` for `max_steps` steps;
    steps after the goal is crafted are not taken (`active` False, state unchanged)."""
    plan = prepare_plan(world, task)

    def body(state, _):
        action = plan_action(world, plan, state)
        new_state, result = step(world, state, action)
        active = ~state.done
        state = jax.tree.map(lambda a, b: jnp.where(active, a, b), new_state, state)
        return state, (action, result, active)

    final, (actions, results, active) = jax.lax.scan(
        body, reset(world, task), None, length=max_steps
    )
    return PlanRollout(
        actions=actions,
        results=results,
        active=active,
        solved=final.done,
        length=active.sum().astype(jnp.int32),
        final_state=final,
    )


def action_to_text(book: RecipeBook, action: Action, command: int | None = None) -> str:
    """A single structured action as the reference's action string, e.g.
    `get 3 oak logs` or `craft 4 oak planks using 1 oak logs`.

    A craft input written as a tag (or an unknown name) is stored as -1 and cannot be
    named from the action alone: pass the command id it was executed from as `command`
    (then the command string is returned).
    """
    kind = int(action.kind)
    if kind == ActionKind.INVENTORY:
        return "inventory"
    if command is not None and command >= 0:
        return book.commands[int(command)]

    def name(index: int, field: str) -> str:
        if not 0 <= index < len(book.items):
            raise ValueError(f"action {field} {index} is not an item index (a tag or unknown)")
        return display_name(book.items[index])

    if kind == ActionKind.GET:
        return f"get {int(action.count)} {name(int(action.item), 'item')}"
    if kind == ActionKind.CRAFT:
        n = int(action.n_inputs)
        parts = ", ".join(
            f"{int(c)} {name(int(i), f'input {j}')}"
            for j, (i, c) in enumerate(zip(action.inputs[:n], action.input_counts[:n], strict=True))
        )
        return f"craft {int(action.count)} {name(int(action.item), 'item')} using {parts}"
    raise ValueError(f"action kind {kind} ({ActionKind(kind).name}) has no text form")


def slice_plan(plan: TaskPlan, capacity: int) -> TaskPlan:
    """The same plan with `capacity` local nodes (exact whenever its closure fits: nodes
    are ordered, so the first `capacity` of a larger plan are this plan's nodes)."""
    lead = plan.node.shape[:-1]
    cut = (slice(None),) * len(lead)
    one = cut + (slice(0, capacity),)
    two = one + (slice(0, capacity),)
    return plan.replace(
        node=plan.node[one],
        kind=plan.kind[one],
        item=plan.item[one],
        recipe=plan.recipe[one],
        out_count=plan.out_count[one],
        depth=plan.depth[one],
        slot_child=plan.slot_child[one],
        slot_count=plan.slot_count[one],
        weight=plan.weight[two],
        member=plan.member[two],
        preference=plan.preference[one],
        overflow=plan.closure_size > capacity,
    )


def steps_to_subgoal(world: World, state: EnvState, subgoal: jnp.ndarray, max_steps: int,
                     plan: TaskPlan | None = None) -> jnp.ndarray:  # fmt: skip
    """How far a subgoal lies along the planner's way to the goal: the number of planner
    steps from `state` (re-planned each step, the true env's rules) after which the
    inventory first holds `subgoal` ([I] counts, the count rule of `data.subgoals.f_sg`):
    0 when it already does, -1 when it does not within `max_steps` steps or before the
    goal is crafted (a subgoal off the planner's way, or asking for more than the plan
    makes). A measure of a proposal's size for one employee episode: at most
    `employee_steps` means the planner would reach it within one. Jittable, vmappable."""
    plan = prepare_plan(world, state.task) if plan is None else plan

    def holds(s):
        return jnp.all((subgoal <= 0) | (s.counts >= subgoal))

    def body(carry, t):
        s, found = carry
        found = jnp.where((found < 0) & holds(s), t, found)
        new, _ = step(world, s, plan_action(world, plan, s))
        s = jax.tree.map(lambda a, b: jnp.where(s.done, b, a), new, s)
        return (s, found), None

    (last, found), _ = jax.lax.scan(
        body, (state, jnp.int32(-1)), jnp.arange(max_steps, dtype=jnp.int32)
    )
    return jnp.where((found < 0) & holds(last), max_steps, found).astype(jnp.int32)


SUBGOAL_ITEMS = 8  # the most items of one subgoal `steps_to_hold` works through


def steps_to_hold(world: World, state: EnvState, subgoal: jnp.ndarray, max_steps: int,
                  width: int = SUBGOAL_ITEMS) -> jnp.ndarray:  # fmt: skip
    """How many planner steps from `state` until the inventory holds `subgoal` ([I] counts,
    the count rule of `data.subgoals.f_sg`) when the planner aims at the subgoal itself,
    whatever the goal: each step works on the first of the subgoal's items (in item
    order) not yet held in full, with that item's own plan from the task's commands (the
    item as root, its whole count as the need, `root_need`), so an item a later one used
    up is made again. 0 when it already holds; -1 when not within `max_steps`, when an
    item cannot be made from the task's commands, or when the subgoal names more than
    `width` items. An upper bound on the fewest steps (the items are not planned
    together), and the measure of a proposal's size for one employee episode that does
    not depend on the route the goal's plan takes. Jittable, vmappable."""
    wanted = subgoal > 0
    items = jnp.argsort(~wanted, stable=True)[:width].astype(jnp.int32)  # wanted ones first
    needs = jnp.where(wanted[items], subgoal[items], 0)
    used = needs > 0
    plans = jax.vmap(lambda item: prepare_plan(world, state.task.replace(goal=item)))(items)
    makeable = jnp.all(~used | plans.solvable)

    def short(s):
        return used & (s.counts[items] < needs)

    def body(carry, t):
        s, found = carry
        found = jnp.where((found < 0) & ~jnp.any(short(s)), t, found)
        k = jnp.argmax(short(s))
        plan = jax.tree.map(lambda x: x[k], plans)
        new, _ = step(world, s, plan_action(world, plan, s, root_need=needs[k]))
        s = jax.tree.map(lambda a, b: jnp.where(found >= 0, b, a), new, s)
        return (s, found), None

    (last, found), _ = jax.lax.scan(
        body, (state, jnp.int32(-1)), jnp.arange(max_steps, dtype=jnp.int32)
    )
    found = jnp.where((found < 0) & ~jnp.any(short(last)), max_steps, found)
    return jnp.where(makeable & (wanted.sum() <= width), found, -1).astype(jnp.int32)
