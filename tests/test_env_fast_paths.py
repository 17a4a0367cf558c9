"""The fast paths of the performance pass against the plain statement of the rules.

The oracles (`scope_jax.env.oracle`: `baseline_step`, `baseline_match_recipe`,
`baseline_sample_task`, `tasks_are_valid`; `scope_jax.text.oracle`:
`baseline_lookup_name`) say the env's rules directly, as the code read before the pass;
here the current `core.step`, `parse.lookup_name` and `sample_task` must agree with them
(step results and states field by field; names exactly), and the assumptions that make
the fast paths exact are checked over the whole world instead of assumed.
"""

import itertools
import os
import random
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.env import core, oracle, tasks
from scope_jax.env.types import Action, ActionKind
from scope_jax.text import parse
from scope_jax.text.action_mix import ActionMix
from scope_jax.text.lexer import Lexer
from scope_jax.text.oracle import baseline_lookup_name
from scope_jax.world.compiled import SLOT_ITEM, SLOT_TAG

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N_TASKS, N_STEPS, LENGTH = 96, 64, 32


@pytest.fixture(scope="module")
def benchmark():
    """benchmarks/env_throughput.py, for the one measurement it reports that is also a
    correctness property: the full-state copies inside the compiled scan loop."""
    sys.path.insert(0, ROOT)
    try:
        from benchmarks import env_throughput
    finally:
        sys.path.remove(ROOT)
    return env_throughput


# --------------------------------------------------------------------- world facts
def test_no_recipe_has_two_slots_one_item_could_fill(world):
    """What makes the greedy match order-independent (see core.matched_recipes)."""
    kind = np.asarray(world.recipe_input_kind)
    index = np.asarray(world.recipe_input_index)
    item_tag = np.asarray(world.item_tag)
    items = np.arange(world.n_items)
    for r in range(kind.shape[0]):
        fills = np.zeros(world.n_items, int)
        for j in range(kind.shape[1]):
            if kind[r, j] == SLOT_ITEM:
                fills += items == index[r, j]
            elif kind[r, j] == SLOT_TAG:
                fills += item_tag == index[r, j]
        assert fills.max() <= 1, f"recipe {r}"


def test_an_items_recipes_all_output_it(world):
    """core.step reports the crafted item as the action's item."""
    out = np.asarray(world.output_recipes)
    output = np.asarray(world.recipe_output)
    for item in range(world.n_items):
        rows = out[item][out[item] >= 0]
        assert (output[rows] == item).all()


def test_compact_goal_lists_hold_the_goal_masks(world):
    for lists, n, mask in (
        (world.goal_tree_commands, world.goal_n_tree, world.goal_tree),
        (world.goal_pool_commands, world.goal_n_pool, world.goal_pool),
    ):
        lists, n, mask = np.asarray(lists), np.asarray(n), np.asarray(mask)
        for g in range(world.n_goals):
            assert lists[g, : n[g]].tolist() == np.flatnonzero(mask[g]).tolist()
            assert (lists[g, n[g] :] == -1).all()


# --------------------------------------------------------------------- recipe matching
def _craft_variants(book, world, rng, recipe_index):
    """Input lists around one recipe: as written, every order, each tag slot filled by
    each member or written as the tag, counts off by one, an input dropped, doubled or
    added, an unknown name."""
    n_items = world.n_items
    recipe = book.recipes[recipe_index]
    slots = []
    for ing in recipe.inputs:
        if ing.is_tag:
            names = [book.items.index(m) for m in book.members(ing.name)]
            names.append(n_items + book.tags.index(ing.name))
        else:
            names = [book.items.index(ing.name)]
        slots.append((names, ing.count))
    out = []
    for _ in range(6):
        written = [(rng.choice(names), count) for names, count in slots]
        out.extend(itertools.islice(itertools.permutations(written), 24))
        k = rng.randrange(len(written))
        off = list(written)
        off[k] = (off[k][0], off[k][1] + rng.choice([-1, 1]))
        out.append(off)
        out.append(written[:k] + written[k + 1 :])
        out.append(written + [written[k]])
        out.append(written + [(rng.randrange(n_items), rng.randint(1, 4))])
        out.append(written[:k] + [(-1, written[k][1])] + written[k + 1 :])
    return [w for w in out if 0 < len(w) <= 5]


def test_recipe_matching_equals_the_greedy_rule_on_every_recipe(book, world):
    rng = random.Random(7)
    items, inputs, counts, n_inputs = [], [], [], []
    for r in range(len(book.recipes)):
        output = book.items.index(book.recipes[r].output)
        for written in _craft_variants(book, world, rng, r):
            pad = 5 - len(written)
            items.append(output)
            inputs.append([name for name, _ in written] + [-1] * pad)
            counts.append([count for _, count in written] + [0] * pad)
            n_inputs.append(len(written))
    n = len(items)
    batch = Action(
        kind=jnp.full(n, ActionKind.CRAFT, jnp.int32),
        item=jnp.asarray(items, jnp.int32),
        count=jnp.ones(n, jnp.int32),
        inputs=jnp.asarray(inputs, jnp.int32),
        input_counts=jnp.asarray(counts, jnp.int32),
        n_inputs=jnp.asarray(n_inputs, jnp.int32),
        bad_input=jnp.full(n, -1, jnp.int32),
    )

    def old(action):
        candidates = world.output_recipes[jnp.maximum(action.item, 0)]
        return jax.vmap(lambda r: oracle.baseline_match_recipe(world, r, action))(candidates)

    def new(action):
        written = jnp.arange(action.inputs.shape[0]) < action.n_inputs
        return core.matched_recipes(world, action, written, action.item)

    a = np.asarray(jax.jit(jax.vmap(old))(batch))
    b = np.asarray(jax.jit(jax.vmap(new))(batch))
    assert a.any(axis=1).sum() > 1000 and (~a.any(axis=1)).sum() > 1000  # both kinds seen
    np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------- whole steps
@pytest.fixture(scope="module")
def stream(book, world, tokenizer):
    """Tasks [N] and parsed ActionMix actions [T, N] (the benchmark's kind of stream)."""
    lexer = Lexer(tokenizer)
    mix = ActionMix(book, random.Random(11))
    keys = jax.random.split(jax.random.key(11), N_TASKS)
    batch = jax.jit(jax.vmap(lambda k: tasks.sample_task(k, world)))(keys)
    tokens = np.zeros((N_STEPS, N_TASKS, LENGTH), np.int32)
    values = np.zeros_like(tokens)
    for s in range(N_TASKS):
        task = jax.tree.map(lambda x, s=s: x[s], batch)
        texts = [
            t
            for t in mix.actions(tasks.task_commands(book, task), 2 * N_STEPS)
            if len(lexer.lex(t).tokens) <= LENGTH
        ][:N_STEPS]
        for t, text in enumerate(texts):
            lexed = lexer.lex(text)
            tokens[t, s, : len(lexed.tokens)] = lexed.tokens
            values[t, s, : len(lexed.values)] = lexed.values
    tables = tokenizer.tables
    actions = jax.jit(jax.vmap(jax.vmap(lambda t, v: parse.parse_action(tables, t, v))))(
        jnp.asarray(tokens), jnp.asarray(values)
    )
    return batch, actions


@pytest.mark.parametrize("strict", [False, True])
def test_step_equals_the_baseline_step_field_by_field(world, stream, strict):
    task, actions = stream

    def play(step_fn):
        def body(state, action):
            new, result = jax.vmap(lambda s, a: step_fn(world, s, a, strict))(state, action)
            return new, (new, result)

        state = jax.vmap(core.reset, in_axes=(None, 0))(world, task)
        return jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)

    old_final, (old_states, old_results) = play(oracle.baseline_step)
    new_final, (new_states, new_results) = play(core.step)
    outcomes = np.bincount(np.asarray(old_results.outcome).ravel(), minlength=9)
    assert (outcomes[:8] > 0).all()  # every outcome but NOT_IN_TASK (rare) occurs
    assert strict or outcomes[8] == 0
    for name in old_results.__dataclass_fields__:
        np.testing.assert_array_equal(
            getattr(old_results, name), getattr(new_results, name), err_msg=name
        )
    for name in ("counts", "present", "stamp", "clock", "steps", "done"):
        np.testing.assert_array_equal(
            getattr(old_states, name), getattr(new_states, name), err_msg=name
        )
    for x, y in zip(jax.tree.leaves(old_final), jax.tree.leaves(new_final), strict=True):
        np.testing.assert_array_equal(x, y)


def test_the_scan_loop_updates_the_state_in_place(world, stream, benchmark):
    """No [B, I] state array is copied inside the compiled scan loop (the baseline step
    copies them every step, which is what the count detects)."""
    task, actions = stream
    state = jax.vmap(core.reset, in_axes=(None, 0))(world, task)

    def copies(step_fn):
        runner = benchmark.scan_runner(step_fn, world)
        text = runner.lower(state, actions).compile().as_text()
        return benchmark.full_state_copies_in_loop(text, N_TASKS, world.n_items)

    assert copies(core.step) == 0
    assert copies(oracle.baseline_step) > 0


# --------------------------------------------------------------------- names
def test_lookup_name_equals_the_full_comparison(tables):
    words = np.asarray(tables.name_words)
    lengths = np.asarray(tables.name_length)
    vocab = np.unique(words[words > 0])
    rng = np.random.default_rng(3)
    rows, starts, sizes = [], [], []
    for k in range(len(lengths)):  # every name, shifted, cut, extended, one word changed
        row = np.zeros(8, np.int32)
        row[1 : 1 + lengths[k]] = words[k, : lengths[k]]
        for start, size in ((1, lengths[k]), (1, lengths[k] - 1), (2, lengths[k] - 1)):
            rows.append(row), starts.append(start), sizes.append(size)
        rows.append(row), starts.append(1), sizes.append(lengths[k] + 1)
        changed = row.copy()
        changed[rng.integers(1, 1 + lengths[k])] = rng.choice(vocab)
        rows.append(changed), starts.append(1), sizes.append(lengths[k])
    for _ in range(5000):  # random word windows of any length, in range or not
        rows.append(rng.choice(vocab, 8).astype(np.int32))
        starts.append(int(rng.integers(0, 4))), sizes.append(int(rng.integers(-1, 7)))
    args = (jnp.asarray(np.stack(rows)), jnp.asarray(starts), jnp.asarray(sizes))

    def run(fn):
        return np.asarray(jax.jit(jax.vmap(lambda t, s, n: fn(tables, t, s, n)))(*args))

    old, new = run(baseline_lookup_name), run(parse.lookup_name)
    np.testing.assert_array_equal(old, new)
    assert set(range(len(lengths))) <= set(new.tolist())  # every name was found


@pytest.fixture(scope="module")
def tables(tokenizer):
    return tokenizer.tables


# --------------------------------------------------------------------- tasks
def test_sampled_distractors_and_order_are_spread_uniformly(world):
    """For one goal with a large pool: each pool command is chosen about 10/|pool| of
    the time, and a tree command lands in each half of the order about equally often."""
    n_pool = np.asarray(world.goal_n_pool)
    g = int(np.argmax(n_pool))
    draws = 4000
    keys = jax.random.split(jax.random.key(5), draws)
    batch = jax.jit(jax.vmap(lambda k: tasks.sample_task(k, world, g)))(keys)
    commands, n = np.asarray(batch.commands), np.asarray(batch.n_commands)
    tree = set(np.flatnonzero(np.asarray(world.goal_tree)[g]).tolist())
    pool = np.flatnonzero(np.asarray(world.goal_pool)[g])
    chosen = np.zeros(world.n_commands)
    for row, k in zip(commands, n, strict=True):
        chosen[[c for c in row[:k] if c not in tree]] += 1
    expected = draws * 10 / len(pool)
    assert np.abs(chosen[pool] - expected).max() < 5 * np.sqrt(expected)
    first_tree = min(tree)
    position = np.array([list(row).index(first_tree) for row in commands])
    early = (position < n / 2).mean()
    assert 0.45 < early < 0.55


def test_baseline_sampler_is_still_valid(world):
    """The validity check (which the benchmark runs too) can fail: a sampler that drops a tree
    command is caught, and both real samplers pass."""
    assert oracle.tasks_are_valid(world, tasks.sample_task, n=64)
    assert oracle.tasks_are_valid(world, oracle.baseline_sample_task, n=64)

    def broken(key, world, goal_index):
        task = tasks.sample_task(key, world, goal_index)
        return task.replace(commands=task.commands.at[0].set(-1))

    assert not oracle.tasks_are_valid(world, broken, n=64)
