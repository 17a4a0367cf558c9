"""Pytrees of the functional TextCraft environment: task, state, action, step result."""

from __future__ import annotations

import enum

import jax.numpy as jnp
from flax import struct

COUNT_DTYPE = jnp.int32
COUNT_MAX = 2**31 - 1  # the most of one item an inventory holds


class ActionKind(enum.IntEnum):
    GET = 0
    CRAFT = 1
    INVENTORY = 2
    UNPARSEABLE = 3  # matches none of the reference's action patterns
    CRAFT_BAD_INPUT = 4  # a craft whose input list has an entry without a count


class Outcome(enum.IntEnum):
    """What a step did; each failure kind has the reference's message in the text env."""

    GOT = 0  # "Got N item"
    CRAFTED = 1  # "Crafted N minecraft:item"
    INVENTORY = 2  # "Inventory: ..."
    NOT_FOUND = 3  # "Could not find item"             (get of a craftable/tag/unknown)
    MISSING_ITEMS = 4  # "Could not find enough items to craft minecraft:x"
    NO_RECIPE = 5  # "Could not find a valid recipe for ItemTagWithCount(...)"
    BAD_INPUT = 6  # "Wrong item format: text"
    UNPARSEABLE = 7  # "Could not execute action"
    NOT_IN_TASK = 8  # strict_commands only: the matched recipe is not a task command
    # A count the reference's text cannot express (negative) or an int32 inventory cannot
    # hold (the step would take a count past 2**31-1): refused, the state unchanged.
    BAD_COUNT = 9


SUCCESS_OUTCOMES = (Outcome.GOT, Outcome.CRAFTED, Outcome.INVENTORY)


@struct.dataclass
class Task:
    """A goal item and its crafting commands (command ids, -1 padded)."""

    goal: jnp.ndarray  # [] int32 item index
    commands: jnp.ndarray  # [M] int32 command ids, valid ones first
    n_commands: jnp.ndarray  # [] int32


@struct.dataclass
class EnvState:
    """The inventory as the reference's dict would hold it, plus the task.

    `present` is key membership (an item can be present with count 0 after `get 0 x`);
    `stamp` is the order in which keys entered the dict, so listing items by stamp
    reproduces the reference's inventory text.
    """

    counts: jnp.ndarray  # [I] COUNT_DTYPE
    present: jnp.ndarray  # [I] bool
    stamp: jnp.ndarray  # [I] int32
    clock: jnp.ndarray  # [] int32: next stamp
    task: Task
    steps: jnp.ndarray  # [] int32
    done: jnp.ndarray  # [] bool: the goal has been crafted


@struct.dataclass
class Action:
    """A structured action. `item` (the got or crafted item) and `inputs` (as written by
    the agent) are *name* indices: an item index 0..I-1, a tag as I + tag index, or -1
    for a name the world does not know. Only items can be held, so a tag or unknown
    input always fails `craft`. `bad_input` is the first input written without a
    count (CRAFT_BAD_INPUT)."""

    kind: jnp.ndarray  # [] int32 ActionKind
    item: jnp.ndarray  # [] int32
    count: jnp.ndarray  # [] int32: get amount / written craft output count
    inputs: jnp.ndarray  # [K] int32
    input_counts: jnp.ndarray  # [K] int32
    n_inputs: jnp.ndarray  # [] int32
    bad_input: jnp.ndarray  # [] int32

    @classmethod
    def make(cls, kind, item=-1, count=0, inputs=(), input_counts=(), bad_input=-1, width=5):
        """A single structured action from Python values (inputs padded to `width`)."""
        inputs, input_counts = list(inputs), list(input_counts)
        if len(inputs) != len(input_counts):
            raise ValueError("inputs and input_counts must have the same length")
        if len(inputs) > width:
            raise ValueError(f"{len(inputs)} inputs do not fit width {width}")
        pad = width - len(inputs)
        counts = {"count": [count], "input_counts": input_counts}
        for name, values in counts.items():
            for value in values:
                if not -(2**31) <= int(value) <= COUNT_MAX:
                    raise ValueError(f"{name} {value} does not fit int32 (counts above "
                                     f"{COUNT_MAX} cannot be held)")  # fmt: skip
        return cls(
            kind=jnp.int32(kind),
            item=jnp.int32(item),
            count=jnp.int32(count),
            inputs=jnp.asarray(inputs + [-1] * pad, jnp.int32),
            input_counts=jnp.asarray(input_counts + [0] * pad, jnp.int32),
            n_inputs=jnp.int32(len(inputs)),
            bad_input=jnp.int32(bad_input),
        )


@struct.dataclass
class StepResult:
    outcome: jnp.ndarray  # [] int32 Outcome
    reward: jnp.ndarray  # [] float32
    terminated: jnp.ndarray  # [] bool: this step crafted the goal
    valid: jnp.ndarray  # [] bool: outcome in SUCCESS_OUTCOMES
    item: jnp.ndarray  # [] int32: item got or crafted (-1 otherwise)
    amount: jnp.ndarray  # [] int32: how many
    recipe: jnp.ndarray  # [] int32: recipe used by a craft (-1 otherwise)
