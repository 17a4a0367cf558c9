"""The networks wired into rollouts: jit, vmap, determinism, EWM gating (random weights)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.agents import policies, rollout
from scope_jax.env import core, tasks
from scope_jax.env.types import ActionKind
from scope_jax.models.config import preset


@pytest.fixture(scope="module")
def setup(tokenizer, world):
    models = policies.Models.from_config(preset("quick", tokenizer.vocab_size))
    params = policies.init_params(models, jax.random.key(0), tokenizer.tables)
    return models, params, tokenizer.tables, world


def test_employee_rollout_in_the_ewm_jits_vmaps_and_repeats(setup):
    models, params, tables, world = setup
    keys = jax.random.split(jax.random.key(1), 4)
    batch = jax.jit(jax.vmap(lambda k, g: tasks.sample_task(k, world, g)))(keys, jnp.arange(4) * 50)
    subgoal = jnp.zeros(world.n_items, jnp.int32).at[0].set(1)

    def one(key, task):
        start = core.reset(world, task)
        return rollout.employee_rollout(
            key,
            policies.employee_fn(models, params, tables),
            policies.ewm_transition(models, params, world, tables),
            start, start, subgoal, subgoal, max_steps=2, retry=False,
        )  # fmt: skip

    run = jax.jit(jax.vmap(one))
    a, b = run(keys, batch), run(keys, batch)
    assert a.tokens.shape == (4, 2, models.length)
    assert (np.asarray(a.tokens) == np.asarray(b.tokens)).all()
    c = run(jax.random.split(jax.random.key(2), 4), batch)
    assert not (np.asarray(a.tokens) == np.asarray(c.tokens)).all()


def test_ewm_rejects_unparseable_actions_without_the_network(setup, book):
    models, params, tables, world = setup
    task = tasks.make_task(book, world, "stick", ["craft 4 stick using 2 planks"])
    state = jax.jit(core.reset)(world, task)
    transition = policies.ewm_transition(models, params, world, tables)
    tokens = jnp.zeros(models.length, jnp.int32).at[0].set(3)  # <unk>
    from scope_jax.text.parse import parse_action

    action = jax.jit(parse_action)(tables, tokens)
    assert int(action.kind) == ActionKind.UNPARSEABLE
    next_state, valid = jax.jit(transition)(jax.random.key(0), state, state, action, tokens)
    assert not bool(valid)
    assert (np.asarray(next_state.counts) == np.asarray(state.counts)).all()


def test_manager_proposal_is_parsed_and_unmapped(setup, book, monkeypatch):
    """The manager's text is parsed in the names the agents see, and its completion check
    reads the true items: with items 0 and 1 swapped, a proposal "1 <item 0>, 3 <item 2>"
    is seen as items 0 and 2 and checked as items 1 and 2. The decoder is stubbed to say
    exactly that (random weights would say nothing parseable, and the check would pass
    whatever the un-mapping did)."""
    from scope_jax.text.render import render_counts

    models, params, tables, world = setup
    n = world.n_items
    swap = jnp.arange(n).at[0].set(1).at[1].set(0)
    said = jnp.zeros(n, jnp.int32).at[0].set(1).at[2].set(3)
    monkeypatch.setattr(
        policies, "_decode", lambda *a, **k: render_counts(tables, said, models.length)
    )
    view = rollout.AgentView(
        counts=jnp.zeros(n, jnp.int32), prev_counts=jnp.zeros(n, jnp.int32),
        target=jnp.zeros(n, jnp.int32), goal=jnp.int32(5),
        commands=jnp.full(world.max_commands, -1, jnp.int32),
    )  # fmt: skip
    tokens, seen, true, ok = jax.jit(
        policies.manager_fn(models, params, tables, shown_to_true=swap)
    )(jax.random.key(0), view)
    assert tokens.shape == (models.length,) and bool(ok)
    assert (np.asarray(seen) == np.asarray(said)).all()
    expected_true = np.zeros(n, np.int32)
    expected_true[[1, 2]] = [1, 3]
    assert (np.asarray(true) == expected_true).all()
    # Without a mapping the two are the same vector.
    _, seen_plain, true_plain, _ = jax.jit(policies.manager_fn(models, params, tables))(
        jax.random.key(0), view
    )
    assert (np.asarray(true_plain) == np.asarray(said)).all()
    assert (np.asarray(seen_plain) == np.asarray(said)).all()


def test_exploring_manager_shows_its_random_subgoal_in_the_remapped_names(setup, book):
    from scope_jax.agents.cem import exploring_manager
    from scope_jax.data.subgoals import shown_to_true
    from scope_jax.text.parse import parse_counts

    models, params, tables, world = setup
    mapping = jnp.asarray(shown_to_true("remap-1.0", world.n_items))
    task = tasks.make_task(book, world, "stick", ["craft 4 stick using 2 planks"])
    view = rollout.AgentView(
        counts=jnp.zeros(world.n_items, jnp.int32), prev_counts=jnp.zeros(world.n_items, jnp.int32),
        target=jnp.zeros(world.n_items, jnp.int32), goal=task.goal, commands=task.commands,
    )  # fmt: skip
    manager = policies.manager_fn(models, params, tables, shown_to_true=mapping)
    explore = jax.jit(exploring_manager(manager, world, tables, 1.0, models.length, mapping))
    named = {book.items.index("minecraft:stick"), book.items.index("minecraft:oak_planks")}
    parse = jax.jit(lambda t: parse_counts(tables, t))
    for k in range(6):
        tokens, seen, true, ok = explore(jax.random.key(k), view)
        (item,) = np.flatnonzero(np.asarray(true))
        assert int(item) in named and bool(ok)
        # what is shown is the remapped name of the true item, and the text says it
        assert int(np.flatnonzero(np.asarray(seen))[0]) == int(np.flatnonzero(mapping == item)[0])
        assert int(item) != int(np.flatnonzero(np.asarray(seen))[0])  # remap-1.0 moves it
        parsed, parsed_ok = parse(tokens)
        assert bool(parsed_ok) and (np.asarray(parsed) == np.asarray(seen)).all()
