"""Pure `reset` / `step` of TextCraft over count vectors (SPEC.md §1.2).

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
* reward 1 and `terminated` whenever the goal item is crafted.

Updates touch only the few items an action names (scatter, not full-vector arithmetic),
so a batch of states stays in place inside `lax.scan`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from scope_jax.env.types import (
    COUNT_DTYPE,
    Action,
    ActionKind,
    EnvState,
    Outcome,
    StepResult,
    Task,
)
from scope_jax.world.compiled import SLOT_EMPTY, SLOT_ITEM, SLOT_TAG, World


def _is_item(world: World, name):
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


def _match_recipe(world: World, recipe, action: Action):
    """Does the written input list match `recipe` exactly (the reference's greedy rule)?"""
    width = action.inputs.shape[0]
    written = jnp.arange(width) < action.n_inputs
    input_is_item = _is_item(world, action.inputs)
    safe_inputs = jnp.where(input_is_item, action.inputs, 0)
    input_tags = jnp.where(input_is_item, world.item_tag[safe_inputs], -1)
    safe_recipe = jnp.maximum(recipe, 0)
    kinds = world.recipe_input_kind[safe_recipe]
    indices = world.recipe_input_index[safe_recipe]
    counts = world.recipe_input_count[safe_recipe]

    used = jnp.zeros(width, bool)
    ok = recipe >= 0
    for j in range(kinds.shape[0]):  # static, K = 5 slots
        is_item = kinds[j] == SLOT_ITEM
        is_tag = kinds[j] == SLOT_TAG
        matches = (is_item & (action.inputs == indices[j])) | (is_tag & (input_tags == indices[j]))
        available = matches & written & ~used & input_is_item
        first = jnp.argmax(available)
        found = available[first]
        slot_ok = found & (action.input_counts[first] == counts[j])
        active = kinds[j] != SLOT_EMPTY
        ok = ok & (~active | slot_ok)
        used = used | (active & found & (jnp.arange(width) == first))
    return ok & jnp.all(used | ~written)


def step(
    world: World, state: EnvState, action: Action, strict_commands: bool = False
) -> tuple[EnvState, StepResult]:
    """One action. `strict_commands` (static): a craft also needs its recipe among the
    task's commands (the paper's world-model definition)."""
    width = action.inputs.shape[0]
    written = jnp.arange(width) < action.n_inputs
    item = action.item
    item_is_item = _is_item(world, item)
    safe_item = jnp.where(item_is_item, item, 0)
    input_is_item = _is_item(world, action.inputs)
    safe_inputs = jnp.where(input_is_item, action.inputs, 0)

    # --- get
    get_ok = item_is_item & world.gettable[safe_item]

    # --- craft: enough items, then an exact recipe match
    held = (
        input_is_item
        & state.present[safe_inputs]
        & (state.counts[safe_inputs] >= action.input_counts)
    )
    have_all = jnp.all(held | ~written)
    candidates = jnp.where(item_is_item, world.output_recipes[safe_item], -1)
    matched = jax.vmap(lambda r: _match_recipe(world, r, action))(candidates)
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
    craft_ok = is_craft & have_all & any_match
    outcome = jnp.select(
        [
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

    # --- apply: remove the written inputs (a key whose count reaches 0 leaves the dict)
    counts, present = state.counts, state.present
    remove = craft_ok & written
    drop = jnp.where(remove, action.inputs, world.n_items)  # out of range: dropped
    counts = counts.at[drop].add(-action.input_counts.astype(COUNT_DTYPE), mode="drop")
    emptied = remove & (counts[safe_inputs] == 0)
    present = present.at[jnp.where(emptied, action.inputs, world.n_items)].set(False, mode="drop")

    # --- add the got or crafted item; a new key takes the next stamp
    gained = jnp.select(
        [outcome == Outcome.GOT, outcome == Outcome.CRAFTED],
        [item, world.recipe_output[jnp.maximum(recipe, 0)]],
        -1,
    )
    amount = jnp.select(
        [outcome == Outcome.GOT, outcome == Outcome.CRAFTED],
        [action.count, world.recipe_output_count[jnp.maximum(recipe, 0)]],
        0,
    )
    adds = gained >= 0
    safe_gained = jnp.maximum(gained, 0)
    is_new = adds & ~present[safe_gained]
    target = jnp.where(adds, gained, world.n_items)
    counts = counts.at[target].add(amount.astype(COUNT_DTYPE), mode="drop")
    present = present.at[target].set(True, mode="drop")
    stamp = state.stamp.at[jnp.where(is_new, gained, world.n_items)].set(state.clock, mode="drop")
    clock = state.clock + is_new.astype(jnp.int32)

    terminated = (outcome == Outcome.CRAFTED) & (gained == state.task.goal)
    new_state = state.replace(
        counts=counts,
        present=present,
        stamp=stamp,
        clock=clock,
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


def holds(state: EnvState, item) -> jnp.ndarray:
    """The inventory holds at least one of `item`."""
    return state.present[item] & (state.counts[item] > 0)
