"""Pure `reset` / `step` of TextCraft over count vectors.

Both are jittable and vmappable and contain no host callbacks. `step` follows the
reference `TextCraft.step` rule for rule:

* `get N x` works for a valid, non-craftable, non-tag item, any N (0 included: the item
  then sits in the inventory with count 0);
* `craft out using c1 x1, c2 x2, ...` first needs every written input in the inventory in
  the written count (each input checked on its own, as the reference does), then must
  match one of `out`'s recipes exactly: the recipe's slots are taken in order, each by the
  first unused written input of the same item (or, for a tag slot, of a member of the
  tag), with the same count, and no written input may be left over.  The recipe's own
  output count is produced; the written one is ignored;
* reward 1 and `terminated` whenever the goal item is crafted;
* a count the reference's text cannot write (a negative get amount or input count) or one
  that would take an int32 inventory count past 2**31-1 (a get or a craft's product) is
  refused as BAD_COUNT, the state unchanged (the reference's Python ints never overflow).

Updates touch only the few items an action names (scatter, not full-vector arithmetic),
so a batch of states stays in place inside `lax.scan`.
"""

from __future__ import annotations

import jax.numpy as jnp

from scope_jax.env.types import (
    COUNT_DTYPE,
    COUNT_MAX,
    Action,
    ActionKind,
    EnvState,
    Outcome,
    StepResult,
    Task,
)
from scope_jax.world.compiled import COUNT_BITS, COUNT_NONE, FILL_BITS, FILL_NONE, World


def is_item(world: World, name):
    """Actions name items (0..I-1) or tags (I..I+T-1, as the parser numbers names) or
    nothing (-1); only items can be held."""
    return (name >= 0) & (name < world.n_items)


def reset(world: World, task: Task) -> EnvState:
    """The empty inventory at the start of `task`."""
    n = world.n_items
    return EnvState(
        counts=jnp.zeros(n, COUNT_DTYPE),
        present=jnp.zeros(n, bool),
        stamp=jnp.zeros(n, jnp.int32),
        clock=jnp.int32(0),
        task=task,
        steps=jnp.int32(0),
        done=jnp.bool_(False),
    )


def matched_recipes(world: World, action: Action, written, safe_item):
    """Which of the item's (up to A) recipes the written input list matches exactly.

    The reference takes a recipe's slots in order, each by the *first* unused written
    input of the same item (or, for a tag slot, of a member of the tag), with the same
    count, and allows no leftover input. In this world no recipe has two slots that one
    item could fill (`compile_world` refuses such a recipe), so each written input can
    only ever go to one slot of a recipe and the greedy rule is order-independent: the
    recipe matches iff it has as many slots as there are written inputs, every written
    input fills a slot, no slot is filled twice, and every input has its slot's count.
    (A first candidate of the wrong count is then the only input that could fill that
    slot.) `world.craft_fill` gives each input's slot per recipe in one lookup; the counts
    are compared all at once, packed COUNT_BITS per slot.
    """
    n_alt = world.craft_n_slots.shape[1]
    n_names = world.craft_fill.shape[1]
    name = jnp.where((action.inputs >= 0) & (action.inputs < n_names - 1), action.inputs, -1)
    fill = world.craft_fill[safe_item, name].astype(jnp.int32)  # [K]; -1: the last column
    shift = FILL_BITS * jnp.arange(n_alt, dtype=jnp.int32)
    slot = (fill[:, None] >> shift[None, :]) & FILL_NONE  # [K, A]
    fills = written[:, None] & (slot != FILL_NONE)
    count = action.input_counts
    count = jnp.where((count >= 0) & (count < COUNT_NONE), count, COUNT_NONE)
    filled = jnp.where(fills, 1 << slot, 0)  # one bit per slot filled
    code = jnp.where(fills, count[:, None] << (COUNT_BITS * slot), 0)
    n_slots = world.craft_n_slots[safe_item]
    every_input = jnp.all(fills | ~written[:, None], axis=0)
    # Inputs that fill distinct slots have distinct bits, so their sum is their union.
    every_slot = jnp.sum(filled, axis=0) == (1 << n_slots) - 1
    return (
        (n_slots == jnp.sum(written))
        & every_input
        & every_slot
        & (jnp.sum(code, axis=0) == world.craft_count_code[safe_item])
    )


def step(
    world: World, state: EnvState, action: Action, strict_commands: bool = False
) -> tuple[EnvState, StepResult]:
    """One action. `strict_commands` (static): a craft also needs its recipe among the
    task's commands (the paper's world-model definition).

    Written for XLA's in-place loop carries: each state array is read by one gather and
    written by one scatter that depends on that gather, so inside `lax.scan` a batch of
    states is updated where it lies (a read of the old array that is not an ancestor of
    its scatter forces a copy of the whole [B, I] array every step)."""
    width = action.inputs.shape[0]
    n = world.n_items
    written = jnp.arange(width) < action.n_inputs
    item = action.item
    item_is_item = is_item(world, item)
    safe_item = jnp.where(item_is_item, item, n)  # row n of the craft tables: no recipes
    input_is_item = is_item(world, action.inputs)
    safe_inputs = jnp.where(input_is_item, action.inputs, 0)

    # --- get
    get_ok = item_is_item & world.gettable[jnp.minimum(safe_item, n - 1)]

    # --- craft: enough items (each input checked on its own), then an exact recipe match
    counts_read = state.counts[jnp.concatenate([safe_inputs, jnp.minimum(safe_item, n - 1)[None]])]
    held_counts, item_count = counts_read[:width], counts_read[width]
    present_read = state.present[
        jnp.concatenate([safe_inputs, jnp.minimum(safe_item, n - 1)[None]])
    ]
    held_present, item_present = present_read[:width], present_read[width] & item_is_item
    held = input_is_item & held_present & (held_counts >= action.input_counts)
    have_all = jnp.all(held | ~written)
    candidates = world.output_recipes[jnp.minimum(safe_item, n - 1)]
    candidates = jnp.where(item_is_item, candidates, -1)
    matched = matched_recipes(world, action, written, safe_item)
    if strict_commands:
        commands = state.task.commands
        in_task = jnp.any(
            (world.recipe_command[jnp.maximum(candidates, 0)][:, None] == commands[None, :])
            & (commands[None, :] >= 0),
            axis=1,
        )
        allowed = matched & in_task
    else:
        allowed = matched
    any_match = jnp.any(allowed)
    recipe = jnp.where(any_match, candidates[jnp.argmax(allowed)], -1)

    kind = action.kind
    is_get = kind == ActionKind.GET
    is_craft = kind == ActionKind.CRAFT
    # Room left below COUNT_MAX for the gained item (an absent item holds 0; a craft
    # first removes its inputs, the gained item among them if it is written there).
    held_item = jnp.where(item_present, item_count, 0)
    removed_item = jnp.sum(jnp.where(written & (action.inputs == item), action.input_counts, 0))
    room = COUNT_MAX - held_item + jnp.where(is_craft, jnp.clip(removed_item, 0, held_item), 0)
    product = world.recipe_output_count[jnp.maximum(recipe, 0)]
    bad_count = (is_get & ((action.count < 0) | (get_ok & (action.count > room)))) | (
        is_craft
        & (jnp.any(written & (action.input_counts < 0)) | (have_all & any_match & (product > room)))
    )
    craft_ok = is_craft & have_all & any_match & ~bad_count
    outcome = jnp.select(
        [
            bad_count,
            is_get & get_ok,
            is_get,
            kind == ActionKind.INVENTORY,
            kind == ActionKind.CRAFT_BAD_INPUT,
            is_craft & ~have_all,
            craft_ok,
            is_craft & jnp.any(matched),  # matched, but not a task command (strict)
            is_craft,
        ],
        [
            Outcome.BAD_COUNT,
            Outcome.GOT,
            Outcome.NOT_FOUND,
            Outcome.INVENTORY,
            Outcome.BAD_INPUT,
            Outcome.MISSING_ITEMS,
            Outcome.CRAFTED,
            Outcome.NOT_IN_TASK,
            Outcome.NO_RECIPE,
        ],
        Outcome.UNPARSEABLE,
    ).astype(jnp.int32)
    got, crafted = outcome == Outcome.GOT, outcome == Outcome.CRAFTED
    # A craft's recipe is one of the item's own, so the gained item is always `item`.
    safe_recipe = jnp.maximum(recipe, 0)
    gained = jnp.where(got | crafted, item, -1)
    amount = jnp.where(
        got, action.count, jnp.where(crafted, world.recipe_output_count[safe_recipe], 0)
    )
    adds = gained >= 0

    # --- apply, from the one gather above. The reference removes every written input
    # (a key whose count reaches 0 leaves the dict), then adds the gained item (a new
    # key takes the next stamp). An input written twice is removed twice.
    remove = craft_ok & written
    same = (action.inputs[:, None] == action.inputs[None, :]) & remove[None, :]
    removed = jnp.sum(jnp.where(same, action.input_counts[None, :], 0), axis=1)
    emptied = remove & (held_counts - removed == 0)
    regained = adds & (action.inputs == gained)  # an emptied input that is also gained
    is_new = adds & ~(item_present & ~jnp.any(emptied & regained))

    count_at = jnp.concatenate(
        [jnp.where(remove, action.inputs, n), jnp.where(adds, gained, n)[None]]
    )
    count_by = jnp.concatenate([-action.input_counts, amount[None]]).astype(state.counts.dtype)
    present_at = jnp.concatenate(
        [jnp.where(emptied & ~regained, action.inputs, n), jnp.where(adds, gained, n)[None]]
    )
    present_to = jnp.concatenate([jnp.zeros(width, bool), jnp.ones(1, bool)])
    terminated = crafted & (gained == state.task.goal)
    new_state = state.replace(
        counts=state.counts.at[count_at].add(count_by, mode="drop"),
        present=state.present.at[present_at].set(present_to, mode="drop"),
        stamp=state.stamp.at[jnp.where(is_new, gained, n)].set(state.clock, mode="drop"),
        clock=state.clock + is_new.astype(jnp.int32),
        steps=state.steps + 1,
        done=state.done | terminated,
    )
    result = StepResult(
        outcome=outcome,
        reward=terminated.astype(jnp.float32),
        terminated=terminated,
        valid=outcome <= Outcome.INVENTORY,
        item=gained,
        amount=amount,
        recipe=recipe,
    )
    return new_state, result


def state_from_counts(world: World, task: Task, counts) -> EnvState:
    """An env state for `task` holding `counts`, keys listed in item order (the agents,
    `f_sg` and validity read only the count vector; the order matters only to the text
    view)."""
    start = reset(world, task)
    counts = jnp.asarray(counts, start.counts.dtype)
    return start.replace(
        counts=counts,
        present=counts > 0,
        stamp=jnp.arange(world.n_items, dtype=jnp.int32),
        clock=jnp.int32(world.n_items),
    )


def holds(state: EnvState, item) -> jnp.ndarray:
    """The inventory holds at least one of `item`."""
    return state.present[item] & (state.counts[item] > 0)
