"""Tokenizer, renderers and the JAX parser: parse(render(x)) == x, and no crash on junk."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.env.types import Action, ActionKind
from scope_jax.text import parse, render
from scope_jax.text.lexer import Lexer
from scope_jax.text.tokenizer import MAX_NUMBER, UNK

L = 32
FIELDS = ("kind", "item", "count", "inputs", "input_counts", "n_inputs", "bad_input")


@pytest.fixture(scope="module")
def tables(tokenizer):
    return tokenizer.tables


def _same(a, b):
    return all(bool(jnp.all(getattr(a, f) == getattr(b, f))) for f in FIELDS)


def test_vocabulary_is_deterministic_and_complete(tokenizer, book):
    from scope_jax.text.tokenizer import Tokenizer

    again = Tokenizer(book)
    assert again.vocab == tokenizer.vocab and again.fingerprint == tokenizer.fingerprint
    assert tokenizer.vocab[:5] == ("<pad>", "<bos>", "<eos>", "<unk>", "<num>")
    assert len(set(tokenizer.vocab)) == tokenizer.vocab_size


def test_every_command_parses_to_its_recipe_and_round_trips(tables, tokenizer, book, world):
    parse_all = jax.jit(jax.vmap(lambda t: parse.parse_action(tables, t)))
    render_all = jax.jit(jax.vmap(lambda c: render.render_command(tables, c, L)))
    tokens = render_all(jnp.arange(world.n_commands))
    actions = parse_all(tokens)
    n_items = len(book.items)
    for c, command in enumerate(book.commands):
        assert tokenizer.decode(tokens[c]) == command
        recipe = book.recipes[book.recipes_of_command[command]]
        assert int(actions.kind[c]) == ActionKind.CRAFT
        assert int(actions.item[c]) == book.items.index(recipe.output)
        assert int(actions.count[c]) == recipe.output_count
        names = [
            n_items + book.tags.index(i.name) if i.is_tag else book.items.index(i.name)
            for i in recipe.inputs
        ]
        assert np.asarray(actions.inputs[c])[: len(names)].tolist() == names
        assert np.asarray(actions.input_counts[c])[: len(names)].tolist() == [
            i.count for i in recipe.inputs
        ]
    again = parse_all(jax.jit(jax.vmap(lambda a: render.render_action(tables, a, L)))(actions))
    assert _same(again, actions)


def test_every_get_round_trips(tables, book):
    gettable = [k for k, i in enumerate(book.items) if book.is_gettable(i)]
    rng = np.random.default_rng(0)
    counts = rng.integers(0, MAX_NUMBER + 1, len(gettable))
    width = parse.action_width(L)
    actions = jax.vmap(
        lambda i, c: Action.make(ActionKind.GET, 0, 0, width=width).replace(item=i, count=c)
    )(jnp.asarray(gettable, jnp.int32), jnp.asarray(counts, jnp.int32))
    tokens = jax.jit(jax.vmap(lambda a: render.render_action(tables, a, L)))(actions)
    back = jax.jit(jax.vmap(lambda t: parse.parse_action(tables, t)))(tokens)
    assert _same(back, actions)
    assert (np.asarray(back.kind) == ActionKind.GET).all()


def test_random_inventories_round_trip_up_to_the_length_limit(tables, book):
    rng = np.random.default_rng(1)
    n = len(book.items)
    batch = []
    for _ in range(300):
        counts = np.zeros(n, np.int32)
        k = rng.integers(0, 8)
        counts[rng.choice(n, k, replace=False)] = rng.integers(1, MAX_NUMBER + 1, k)
        batch.append(counts)
    batch = jnp.asarray(np.stack(batch))
    tokens = jax.jit(jax.vmap(lambda c: render.render_counts(tables, c, 64)))(batch)
    back, ok = jax.jit(jax.vmap(lambda t: parse.parse_counts(tables, t)))(tokens)
    used = np.asarray((tokens != 0).sum(1))
    fits = used < 64  # only inventories that fit are required to round-trip
    assert fits.mean() > 0.9
    assert np.asarray(ok)[fits].all()
    assert (np.asarray(back)[fits] == np.asarray(batch)[fits]).all()


def test_unknown_words_and_junk_parse_to_unparseable_or_unknown(tables, tokenizer):
    lexer = Lexer(tokenizer)
    cases = {
        "dance": ActionKind.UNPARSEABLE,
        "get many oak logs": ActionKind.UNPARSEABLE,
        "get 2 xyzzy": ActionKind.GET,
        "craft 1 stick using 2 foo": ActionKind.CRAFT,
        "craft 1 stick using two oak planks": ActionKind.CRAFT_BAD_INPUT,
        "craft 1 stick": ActionKind.UNPARSEABLE,
        "inventory now": ActionKind.INVENTORY,
    }
    written = [lexer.lex(text).tokens for text in cases]
    written = np.asarray([t + [0] * (L - len(t)) for t in written], np.int32)
    # ... and random token soup, which never raises and always yields a defined kind; one
    # batch, one compiled parse.
    rng = np.random.default_rng(2)
    soup = rng.integers(0, tokenizer.vocab_size, (500, L)).astype(np.int32)
    parse_all = jax.jit(jax.vmap(lambda t: parse.parse_action(tables, t)))
    kinds = np.asarray(parse_all(jnp.asarray(np.concatenate([written, soup]))).kind)
    for (text, kind), got in zip(cases.items(), kinds[: len(cases)], strict=True):
        assert got == kind, text
    assert set(kinds[len(cases) :].tolist()) <= set(int(k) for k in ActionKind)
    assert tokenizer.name_tokens("oak  logs") == [UNK]
    assert tokenizer.name_tokens("oak logs") != [UNK]


def test_subgoal_parse_rejects_tags_and_malformed_entries(tables, tokenizer):
    parse_counts = jax.jit(lambda t: parse.parse_counts(tables, t))  # compiled once, not per op
    for text, ok in [
        ("2 stick, 1 oak planks", True),
        ("2 planks", False),
        ("stick", False),
        ("", True),
        ("2 stick,", False),
    ]:
        ids = tokenizer.encode(text)
        tokens = jnp.asarray(ids + [0] * (L - len(ids)), jnp.int32)
        _, good = parse_counts(tokens)
        assert bool(good) == ok, text
