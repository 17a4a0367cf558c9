"""The env's rules written plainly: the oracles that the fast `core.step` and
`tasks.sample_task` must equal.

`core.step` and `tasks.sample_task` are written for speed (scatters that keep a batch of
states in place inside `lax.scan`, a recipe match that looks only at what an action can
match, a distractor draw that spends one random number per distractor).  The functions
here say the same rules in the most direct form, as the code read before that
performance pass:

* `baseline_match_recipe`: the reference's greedy match of a written input list against
  one recipe, slot by slot;
* `baseline_step`: a step that tries every recipe of the crafted item and updates the
  inventory with plain scatters;
* `baseline_sample_task`: a task as the goal's whole tree plus the `n_distractors` pool
  commands of highest uniform priority, in a uniformly random order;
* `tasks_are_valid`: what every sampled task must satisfy, for any sampler.

The fast paths must give the same step results and states, field by field, and valid
tasks (tests/test_env_fast_paths.py); benchmarks/env_throughput.py times both forms side
by side.  These are not used on any training or evaluation path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.env import core
from scope_jax.env.types import (
    COUNT_DTYPE,
    Action,
    ActionKind,
    EnvState,
    Outcome,
    StepResult,
    Task,
)
from scope_jax.world.compiled import MAX_DISTRACTORS, SLOT_EMPTY, SLOT_ITEM, SLOT_TAG, World


def baseline_match_recipe(world: World, recipe, action: Action):
    """Does the written input list match `recipe` exactly?  The recipe's slots are taken
    in order, each by the first unused written input of the same item (or, for a tag
    slot, of a member of the tag) with the same count, and no written input may be left
    over: the reference's greedy rule.  A recipe index < 0 matches nothing."""
    width = action.inputs.shape[0]
    written = jnp.arange(width) < action.n_inputs
    input_is_item = core.is_item(world, action.inputs)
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


def baseline_step(
    world: World, state: EnvState, action: Action, strict_commands: bool = False
) -> tuple[EnvState, StepResult]:
    """One env step, stated plainly; `core.step` must give the same state and result.

    The greedy match is tried against every recipe of the named item, and the first
    one that matches (and, under `strict_commands`, is one of the task's commands) is
    crafted.  Slow by design: two scatters per state array with reads between them
    force XLA to copy the whole [B, I] array every step inside `lax.scan`, which is
    what the fast path avoids."""
    width = action.inputs.shape[0]
    written = jnp.arange(width) < action.n_inputs
    item = action.item
    item_is_item = core.is_item(world, item)
    safe_item = jnp.where(item_is_item, item, 0)
    input_is_item = core.is_item(world, action.inputs)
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
    matched = jax.vmap(lambda r: baseline_match_recipe(world, r, action))(candidates)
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


def baseline_sample_task(
    key: jax.Array, world: World, goal_index=None, n_distractors: int = MAX_DISTRACTORS
) -> Task:
    """A task for goal `goals[goal_index]` (uniform over goals when None), stated
    plainly: the goal's whole recipe tree plus the `n_distractors` pool commands of
    highest uniform priority, in a uniformly random order, -1 padded.  It draws a random
    number for every one of the C commands and sorts them all twice; `tasks.sample_task`
    draws the same distribution of tasks (not the same tasks from a key) far cheaper."""
    k_goal, k_pick, k_order = jax.random.split(key, 3)
    if goal_index is None:
        goal_index = jax.random.randint(k_goal, (), 0, world.n_goals)
    goal_index = jnp.asarray(goal_index, jnp.int32)
    tree = world.goal_tree[goal_index]
    pool = world.goal_pool[goal_index]
    # Distractors: the n pool entries of highest uniform priority.
    priority = jnp.where(pool, jax.random.uniform(k_pick, pool.shape), -1.0)
    rank = jnp.argsort(-priority)
    chosen = jnp.zeros_like(pool).at[rank[:n_distractors]].set(True) & pool
    selected = tree | chosen
    # Random order of the selected commands, then the padding.
    order_key = jnp.where(selected, jax.random.uniform(k_order, pool.shape), 2.0)
    order = jnp.argsort(order_key)[: world.max_commands]
    n = selected.sum().astype(jnp.int32)
    commands = jnp.where(jnp.arange(world.max_commands) < n, order, -1).astype(jnp.int32)
    return Task(goal=world.goals[goal_index], commands=commands, n_commands=n)


def tasks_are_valid(world, sampler, n: int = 397 * 2) -> bool:
    """Does `sampler(key, world, goal_index)` give valid tasks on `n` keys?  Every task
    must hold its goal's whole tree plus min(MAX_DISTRACTORS, pool size) distinct pool
    distractors, -1 padded, and the same keys must give the same tasks."""
    keys = jax.random.split(jax.random.key(2), n)
    goals = jnp.arange(n, dtype=jnp.int32) % world.n_goals
    draw = jax.jit(jax.vmap(lambda k, g: sampler(k, world, g)))
    batch, again = draw(keys, goals), draw(keys, goals)
    if not all(
        np.array_equal(x, y)
        for x, y in zip(jax.tree.leaves(batch), jax.tree.leaves(again), strict=True)
    ):
        return False
    tree, pool = np.asarray(world.goal_tree), np.asarray(world.goal_pool)
    for row, g in enumerate(np.asarray(goals)):
        k = int(batch.n_commands[row])
        ids = np.asarray(batch.commands[row])
        chosen = np.zeros(world.n_commands, bool)
        chosen[ids[:k]] = True
        extra = chosen & ~tree[g]
        if not (
            (ids[k:] == -1).all()
            and len(set(ids[:k].tolist())) == k
            and (chosen >= tree[g]).all()
            and (extra <= pool[g]).all()
            and extra.sum() == min(MAX_DISTRACTORS, pool[g].sum())
        ):
            return False
    return True
