"""Tasks: jittable sampling as the reference's `reset` does it, and JSONL task files.

A sampled task holds every command of the goal's recipe tree plus up to
`MAX_DISTRACTORS` distractors drawn without replacement from the goal's pool (recipes
that use an ingredient of the tree), in a random order, padded with -1 to
`world.max_commands`.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.env.types import COUNT_MAX, Task
from scope_jax.errors import ConfigError
from scope_jax.world.compiled import MAX_DISTRACTORS, World
from scope_jax.world.recipes import RecipeBook, display_name


def goal_index_for_seed(world: World, seed) -> jnp.ndarray:
    """The reference's goal choice: `goals[seed % n_goals]` (goals sorted by depth)."""
    return jnp.asarray(seed, jnp.int32) % world.n_goals


def sample_task(
    key: jax.Array, world: World, goal_index=None, n_distractors: int = MAX_DISTRACTORS
) -> Task:
    """A task for goal `goals[goal_index]` (uniform over goals when None).

    Works on the goal's compact command lists (`world.goal_tree_commands`,
    `world.goal_pool_commands`), so it draws only as many random numbers as it needs:
    the distractors are a uniform `min(n_distractors, pool size)`-subset of the pool by
    Floyd's algorithm (one integer per distractor), then tree + distractors are put in a
    uniformly random order by sorting random keys (one per command slot)."""
    k_goal, k_pick, k_order = jax.random.split(key, 3)
    if goal_index is None:
        goal_index = jax.random.randint(k_goal, (), 0, world.n_goals)
    goal_index = jnp.asarray(goal_index, jnp.int32)
    pool, n_pool = world.goal_pool_commands[goal_index], world.goal_n_pool[goal_index]
    tree, n_tree = world.goal_tree_commands[goal_index], world.goal_n_tree[goal_index]

    chosen = _floyd_subset(k_pick, n_pool, n_distractors)  # positions in `pool`, -1 unused
    distractors = jnp.where(chosen >= 0, pool[jnp.maximum(chosen, 0)], -1)
    pieces = jnp.concatenate([tree, distractors])
    m = world.max_commands
    if pieces.shape[0] < m:
        pieces = jnp.concatenate([pieces, jnp.full(m - pieces.shape[0], -1, pieces.dtype)])
    shuffled = pieces[_random_order(k_order, pieces >= 0)]
    n = n_tree + jnp.sum(chosen >= 0).astype(jnp.int32)
    commands = jnp.where(jnp.arange(m) < n, shuffled[:m], -1).astype(jnp.int32)
    return Task(goal=world.goals[goal_index], commands=commands, n_commands=n)


def _random_order(key: jax.Array, valid) -> jnp.ndarray:
    """Positions of `valid` ([N] bool, N <= 128): the valid ones in a uniformly random
    order (24 random bits each; equal bits keep position order), then the others.

    One sort of packed uint32 keys (random bits above, the position in the low 7 bits,
    the top bit set for invalid entries), so XLA sorts a single plain array (a sort with
    a value operand calls a comparator per comparison, several times slower on CPU)."""
    n = valid.shape[0]
    if n > 128:
        raise ValueError(f"_random_order handles at most 128 entries, got {n}")
    position = jnp.arange(n, dtype=jnp.uint32)
    bits = jax.random.bits(key, (n,), jnp.uint32) >> 8 << 7
    packed = jnp.where(valid, bits, jnp.uint32(2**31)) | position
    return (jnp.sort(packed) & 127).astype(jnp.int32)


def _floyd_subset(key: jax.Array, n, k: int) -> jnp.ndarray:
    """A uniformly random `min(k, n)`-subset of range(n) (traced n, static k) as [k]
    positions, -1 padded. Floyd's algorithm: for j = n-k' .. n-1 take t ~ U{0..j}, or j
    itself if t is already taken."""
    if k == 0:
        return jnp.zeros(0, jnp.int32)
    take = jnp.minimum(k, n)
    j = n - take + jnp.arange(k, dtype=jnp.int32)  # step i is active iff i < take
    draws = jax.random.randint(key, (k,), 0, jnp.maximum(j + 1, 1), dtype=jnp.int32)
    picked = jnp.full(k, -1, jnp.int32)
    for i in range(k):  # static and short: at most MAX_DISTRACTORS steps
        t = jnp.where(jnp.any(picked == draws[i]), j[i], draws[i])
        picked = picked.at[i].set(jnp.where(i < take, t, -1))
    return picked


def make_task(book: RecipeBook, world: World, goal: str, commands: Sequence[str]) -> Task:
    """A task from a goal display name (or id) and command strings; raises
    `UnknownTaskItem` naming every unknown goal or command."""
    problems = task_problems(book, goal, commands)
    if problems:
        raise UnknownTaskItem("; ".join(problems))
    goal_id = goal if goal.startswith("minecraft:") else book.item_for_name(goal)
    ids = [book.command_index[c] for c in commands]
    if len(ids) > world.max_commands:
        raise ConfigError(f"{len(ids)} commands exceed the task width {world.max_commands}")
    padded = np.full(world.max_commands, -1, np.int32)
    padded[: len(ids)] = ids
    return Task(
        goal=jnp.int32(book.items.index(goal_id)),
        commands=jnp.asarray(padded),
        n_commands=jnp.int32(len(ids)),
    )


class UnknownTaskItem(ConfigError):
    """A task names a goal or a command that is not in the world."""


def task_problems(book: RecipeBook, goal: str, commands: Sequence[str]) -> list[str]:
    problems = []
    goal_id = goal if goal.startswith("minecraft:") else book.item_for_name(goal)
    if not book.is_item(goal_id):
        problems.append(f"unknown goal {goal!r}")
    elif goal_id not in book.recipes_of:
        problems.append(f"goal {goal!r} has no recipe")
    for c in commands:
        if c not in book.command_index:
            bad = [
                int(t) for t in re.findall(r"(?<![\w-])-?\d+", c) if not 0 <= int(t) <= COUNT_MAX
            ]
            if bad:  # no command of the world could hold it: say why, not just "unknown"
                problems.append(f"bad count {bad[0]} in command {c!r} (counts are 0..{COUNT_MAX})")
            else:
                problems.append(f"unknown command {c!r}")
    return problems


@dataclasses.dataclass
class TaskRecord:
    """One line of a task file, kept with its metadata."""

    line: int
    goal: str
    commands: list[str]
    meta: dict


@dataclasses.dataclass
class TaskFile:
    records: list[TaskRecord]
    errors: list[str]  # "line N: ..." for each line that was not loaded
    path: str = ""

    def stack(self, book: RecipeBook, world: World) -> Task:
        """All loaded tasks as one batched Task (leading axis = records); a file with none
        raises `ConfigError` naming each line's reason (there is no batch of no tasks)."""
        if not self.records:
            reasons = self.errors or ["the file holds no task lines (it is empty or blank)"]
            raise ConfigError(f"{self.path}: no task could be loaded:\n  " + "\n  ".join(reasons))
        tasks = [make_task(book, world, r.goal, r.commands) for r in self.records]
        return jax.tree.map(lambda *xs: jnp.stack(xs), *tasks)


def load_task_file(path: str, book: RecipeBook, max_commands: int | None = None) -> TaskFile:
    """Read a JSONL task file (`goal`, `commands`, any other fields kept as metadata).

    Never raises on bad content: every malformed line, unknown goal and unknown command,
    and with `max_commands` (the world's task width) every line listing more commands
    than that, is reported by line number and name in `errors`, and every good line
    still loads.  A file that is not UTF-8 text raises `ConfigError` naming it.
    """
    try:
        with open(path, encoding="utf-8") as fp:
            lines = fp.read().splitlines()
    except UnicodeDecodeError as error:
        raise ConfigError(f"{path}: not UTF-8 text ({error.reason} at byte {error.start}); "
                          "a task file is JSON lines") from error  # fmt: skip
    return parse_task_lines(lines, book, path, max_commands)


def parse_task_lines(lines: Iterable[str], book: RecipeBook, path: str = "",
                     max_commands: int | None = None) -> TaskFile:  # fmt: skip
    records, errors = [], []
    where = f"{path}:" if path else "line "
    for number, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        try:
            row = json.loads(text)
        except json.JSONDecodeError as e:
            errors.append(f"{where}{number}: not JSON ({e.msg})")
            continue
        if not isinstance(row, dict):
            errors.append(f"{where}{number}: expected a JSON object")
            continue
        goal, commands = row.get("goal"), row.get("commands")
        if not isinstance(goal, str):
            errors.append(f"{where}{number}: missing or non-string field 'goal'")
            continue
        if not isinstance(commands, list) or not all(isinstance(c, str) for c in commands):
            errors.append(f"{where}{number}: field 'commands' must be a list of strings")
            continue
        problems = task_problems(book, goal, commands)
        if max_commands is not None and len(commands) > max_commands:
            problems.append(f"{len(commands)} commands, more than the task width {max_commands}")
        if problems:
            errors.extend(f"{where}{number}: {p}" for p in problems)
            continue
        meta = {k: v for k, v in row.items() if k not in ("goal", "commands")}
        records.append(TaskRecord(number, goal, list(commands), meta))
    return TaskFile(records, errors, path)


def task_commands(book: RecipeBook, task: Task) -> list[str]:
    """The command strings of a (single) task, in its order."""
    ids = np.asarray(task.commands)[: int(task.n_commands)]
    return [book.commands[int(k)] for k in ids]


def task_goal_name(book: RecipeBook, task: Task) -> str:
    return display_name(book.items[int(task.goal)])


def task_observation(book: RecipeBook, task: Task) -> str:
    """The reference's reset observation text for a task."""
    return "Crafting commands:\n{}\n\nGoal: craft {}.".format(
        "\n".join(task_commands(book, task)), task_goal_name(book, task)
    )
