"""Parsing token arrays into structured actions and count vectors, in JAX.

The token grammar (what `scope_jax.text.lexer` produces from a typed string and what the
renderers write):

    get NUM NAME
    craft [NUM] NAME using NUM NAME {, NUM NAME}
    inventory ...
    anything else                      -> UNPARSEABLE

NUM is a number token ("0".."256") or <num> with its value in the side array `values`.
NAME is the word sequence of an item or tag display name, matched exactly against the
world's name table; the craft's output/input split is at the *last* `using` (the
reference's greedy regex). An input entry that is not `NUM NAME` (at least one word)
makes the craft CRAFT_BAD_INPUT, with the index of the first such entry. Unknown words
never raise: they simply match no name.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from scope_jax.env.types import Action, ActionKind
from scope_jax.text.tokenizer import (
    BOS,
    COMMA,
    CRAFT,
    EOS,
    GET,
    INVENTORY,
    MAX_NAME_WORDS,
    NUM,
    PAD,
    USING,
    Tables,
    name_hash,
)


def action_width(length: int) -> int:
    """Input slots a craft of `length` tokens can need: every well-formed entry, plus
    room for the index of the first malformed one."""
    return max(1, (length - 2) // 3 + 1)


def _strip(tokens, values):
    """Drop a leading <bos>; return tokens, values, the end of the content."""
    length = tokens.shape[0]
    if values is None:
        values = jnp.zeros_like(tokens)
    has_bos = tokens[0] == BOS
    shifted = jnp.concatenate([tokens[1:], jnp.array([PAD], tokens.dtype)])
    shifted_values = jnp.concatenate([values[1:], jnp.zeros(1, values.dtype)])
    tokens = jnp.where(has_bos, shifted, tokens)
    values = jnp.where(has_bos, shifted_values, values)
    stop = (tokens == PAD) | (tokens == EOS)
    end = jnp.where(jnp.any(stop), jnp.argmax(stop), length)
    return tokens, values, end


def _comma_positions(commas, width: int, end):
    """Positions of the first `width` True entries of `commas` ([L] bool), `end` for the
    missing ones. The (k+1)-th comma sits after exactly as many positions as have fewer
    than k+1 commas up to and including them (a count, not a scatter like `nonzero`)."""
    seen = jnp.cumsum(commas)  # commas at or before each position
    k = jnp.arange(width)
    at = jnp.sum(seen[None, :] <= k[:, None], axis=1)
    return jnp.where(k < seen[-1], at, end)


def _numbers(tables: Tables, tokens, values):
    value = tables.number_value[tokens]
    return jnp.where(tokens == NUM, values, value)


def lookup_name(tables: Tables, tokens, start, length):
    """Index of the name (items, then tags) written at tokens[start:start+length], or -1.

    Exact: the window's hash bucket holds every name the window can be (at most
    NAME_BUCKET_SIZE), and each of them is compared with the window word by word."""
    offsets = jnp.arange(MAX_NAME_WORDS)
    positions = jnp.clip(start + offsets, 0, tokens.shape[0] - 1)
    window = jnp.where(offsets < length, tokens[positions], PAD)
    bucket = name_hash(window, length, tables.name_hash_multiplier)
    candidates = tables.name_hash_table[bucket]  # [NAME_BUCKET_SIZE], -1 padded
    safe = jnp.maximum(candidates, 0)
    same = (tables.name_length[safe] == length) & jnp.all(
        tables.name_words[safe] == window[None, :], axis=1
    )
    hit = (candidates >= 0) & same  # names are distinct: at most one hit
    found = jnp.any(hit) & (length >= 1) & (length <= MAX_NAME_WORDS)
    return jnp.where(found, jnp.max(jnp.where(hit, candidates, -1)), -1).astype(jnp.int32)


def _lookup_names(tables: Tables, tokens, starts, lengths):
    """`lookup_name` of several windows at once ([N] starts and lengths)."""
    return jax.vmap(lambda s, n: lookup_name(tables, tokens, s, n))(starts, lengths)


def parse_action(tables: Tables, tokens, values=None, width: int | None = None) -> Action:
    """Token ids [L] (+ optional side values for <num>) -> structured `Action`."""
    length = tokens.shape[0]
    if length < 3:
        raise ValueError(f"action token arrays need length >= 3, got {length}")
    width = width or action_width(length)
    tokens, values, end = _strip(tokens, values)
    number = _numbers(tables, tokens, values)
    is_number = number >= 0
    position = jnp.arange(length)
    inside = position < end
    verb = tokens[0]
    second_number = is_number[1] & (end >= 2)

    # get NUM NAME
    get_form = (verb == GET) & (end >= 3) & second_number

    # craft [NUM] NAME using entries
    using_at = jnp.max(jnp.where((tokens == USING) & inside, position, -1))
    craft_form = (verb == CRAFT) & (using_at >= 2)
    out_counted = second_number & (using_at >= 3)
    out_start = jnp.where(out_counted, 2, 1)
    out_count = jnp.where(out_counted, number[1], 1)

    commas = (tokens == COMMA) & inside & (position > using_at)
    comma_at = _comma_positions(commas, width, end)
    n_entries = jnp.sum(commas) + 1
    starts = jnp.concatenate([jnp.reshape(using_at + 1, (1,)), comma_at[:-1] + 1])
    stops = comma_at
    entry_length = stops - starts
    exists = jnp.arange(width) < n_entries
    first_token_number = is_number[jnp.clip(starts, 0, length - 1)]
    well_formed = (entry_length >= 2) & first_token_number
    bad = exists & ~well_formed
    # Every name of the action in one vectorised lookup: the get's item, the craft's
    # output, then each input entry's name (after its count).
    name_start = jnp.concatenate([jnp.stack([2, out_start]), starts + 1])
    name_length = jnp.concatenate([jnp.stack([end - 2, using_at - out_start]), entry_length - 1])
    names = _lookup_names(tables, tokens, name_start, name_length)
    get_item, out_item, inputs = names[0], names[1], names[2:]
    input_counts = jnp.where(exists, number[jnp.clip(starts, 0, length - 1)], 0)

    kind = jnp.select(
        [
            craft_form & jnp.any(bad),
            craft_form,
            get_form,
            verb == INVENTORY,
        ],
        [ActionKind.CRAFT_BAD_INPUT, ActionKind.CRAFT, ActionKind.GET, ActionKind.INVENTORY],
        ActionKind.UNPARSEABLE,
    ).astype(jnp.int32)
    is_craft = craft_form
    return Action(
        kind=kind,
        item=jnp.where(is_craft, out_item, jnp.where(get_form, get_item, -1)).astype(jnp.int32),
        count=jnp.where(is_craft, out_count, jnp.where(get_form, number[1], 0)).astype(jnp.int32),
        inputs=jnp.where(is_craft & exists, inputs, -1).astype(jnp.int32),
        input_counts=jnp.where(is_craft, input_counts, 0).astype(jnp.int32),
        n_inputs=jnp.where(is_craft, jnp.minimum(n_entries, width), 0).astype(jnp.int32),
        bad_input=jnp.where(is_craft & jnp.any(bad), jnp.argmax(bad), -1).astype(jnp.int32),
    )


def parse_counts(tables: Tables, tokens, values=None):
    """Inventory/subgoal tokens `NUM NAME {, NUM NAME}` -> (count vector [I], ok).

    An empty sequence is the empty inventory. `ok` is False if any entry is malformed or
    names something that is not an item; the counts then hold the well-formed entries.
    """
    length = tokens.shape[0]
    width = max(1, (length + 1) // 3)
    tokens, values, end = _strip(tokens, values)
    number = _numbers(tables, tokens, values)
    position = jnp.arange(length)
    commas = (tokens == COMMA) & (position < end)
    comma_at = _comma_positions(commas, width, end)
    n_entries = jnp.where(end > 0, jnp.sum(commas) + 1, 0)
    starts = jnp.concatenate([jnp.zeros(1, comma_at.dtype), comma_at[:-1] + 1])
    entry_length = comma_at - starts
    exists = jnp.arange(width) < n_entries
    count = number[jnp.clip(starts, 0, length - 1)]
    items = _lookup_names(tables, tokens, starts + 1, entry_length - 1)
    good = (entry_length >= 2) & (count >= 0) & (items >= 0) & (items < tables.n_items)
    ok = jnp.all(good | ~exists) & (jnp.sum(commas) + 1 <= width)
    target = jnp.where(exists & good, items, tables.n_items)
    counts = jnp.zeros(tables.n_items, jnp.int32).at[target].add(jnp.maximum(count, 0), mode="drop")
    return counts, ok
