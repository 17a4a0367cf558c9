"""Rendering structured values to fixed-length token arrays, in JAX.

Every renderer writes content-only tokens (no <bos>/<eos>), PAD padded to `length` and
truncated beyond it, in the grammar `scope_jax.text.parse` reads:

    inventory / subgoal : NUM NAME {, NUM NAME}   items in canonical (index) order
    action              : get NUM NAME | craft NUM NAME using NUM NAME {, NUM NAME}
                          | inventory | <unk>
    command             : as the task lists it
    goal                : NAME

Counts above MAX_NUMBER render as <num> (their value is not kept).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from scope_jax.env.types import Action, ActionKind
from scope_jax.text.tokenizer import (
    COMMA,
    CRAFT,
    FIRST_NUMBER,
    GET,
    INVENTORY,
    MAX_NAME_WORDS,
    MAX_NUMBER,
    NUM,
    PAD,
    UNK,
    USING,
    Tables,
)

PIECE = MAX_NAME_WORDS + 2  # NUM NAME "," — the widest piece


def number_token(value):
    value = jnp.asarray(value, jnp.int32)
    return jnp.where((value >= 0) & (value <= MAX_NUMBER), FIRST_NUMBER + value, NUM)


def pack(pieces, lengths, length: int):
    """Concatenate the first `lengths[p]` tokens of each piece row into [length]."""
    offsets = jnp.cumsum(lengths) - lengths
    width = pieces.shape[1]
    column = jnp.arange(width)
    position = offsets[:, None] + column[None, :]
    keep = column[None, :] < lengths[:, None]
    position = jnp.where(keep, position, length)  # out of range: dropped
    out = (
        jnp.zeros(length, jnp.int32)
        .at[position.reshape(-1)]
        .set(pieces.reshape(-1).astype(jnp.int32), mode="drop")
    )
    return out


def _entry(tables: Tables, count, item, comma):
    """The piece `NUM NAME [,]` for one item (an unknown item renders as <unk>)."""
    safe = jnp.maximum(item, 0)
    words = jnp.where(item >= 0, tables.name_words[safe], jnp.array([UNK] + [PAD] * 4))
    n_words = jnp.where(item >= 0, tables.name_length[safe], 1)
    row = jnp.concatenate([number_token(count)[None], words, jnp.array([PAD])])
    row = jnp.where(comma, row.at[1 + n_words].set(COMMA), row)
    return row, 1 + n_words + comma.astype(jnp.int32)


def render_counts(tables: Tables, counts, length: int):
    """A count vector (inventory or subgoal) -> tokens, items with count > 0 in index order."""
    slots = max(1, (length + 1) // 3)
    (items,) = jnp.nonzero(counts > 0, size=slots, fill_value=-1)
    n = jnp.sum(items >= 0)
    comma = jnp.arange(slots) < n - 1
    rows, lengths = _render_entries(tables, counts[jnp.maximum(items, 0)], items, comma)
    lengths = jnp.where(items >= 0, lengths, 0)
    return pack(rows, lengths, length)


def _render_entries(tables, counts, items, comma):
    return jax.vmap(lambda c, i, m: _entry(tables, c, i, m))(counts, items, comma)


def render_goal(tables: Tables, item, length: int):
    row = tables.name_words[item]
    return pack(row[None, :], tables.name_length[item][None], length)


def render_command(tables: Tables, command, length: int):
    row = tables.command_tokens[command]
    return pack(row[None, :], tables.command_length[command][None], length)


def render_action(tables: Tables, action: Action, length: int):
    """A structured action -> tokens (inputs beyond what fits are truncated)."""
    width = action.inputs.shape[0]
    is_get = action.kind == ActionKind.GET
    is_craft = action.kind == ActionKind.CRAFT
    head_verb = jnp.select(
        [is_get, is_craft, action.kind == ActionKind.INVENTORY], [GET, CRAFT, INVENTORY], UNK
    )
    head, head_length = _entry(tables, action.count, action.item, jnp.bool_(False))
    head = jnp.concatenate([head_verb[None], head])
    head_length = jnp.where(is_get | is_craft, head_length + 1, 1)
    using = jnp.zeros(PIECE + 1, jnp.int32).at[0].set(USING)
    comma = jnp.arange(width) < action.n_inputs - 1
    rows, lengths = _render_entries(tables, action.input_counts, action.inputs, comma)
    lengths = jnp.where(is_craft & (jnp.arange(width) < action.n_inputs), lengths, 0)
    rows = jnp.pad(rows, ((0, 0), (0, 1)))
    pieces = jnp.concatenate([head[None], using[None], rows])
    piece_lengths = jnp.concatenate([head_length[None], jnp.where(is_craft, 1, 0)[None], lengths])
    return pack(pieces, piece_lengths, length)
