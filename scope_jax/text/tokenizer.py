"""Word-level vocabulary derived deterministically from the world.

Layout of the ids (stable for a given recipe book):
  0 <pad>, 1 <bos>, 2 <eos>, 3 <unk>, 4 <num>  -- specials; <num> is a number written
                                                  with its value beside the token ids
  5 craft, 6 get, 7 using, 8 inventory, 9 ","   -- the grammar's words
  10 .. 10+MAX_NUMBER                            -- the numbers "0" .. "MAX_NUMBER"
  then every word of every item and tag display name, sorted.

`Tables` holds the arrays the JAX parser and renderer need (name table, number values,
command token table); it is a pytree and can be passed into jitted functions.
"""

from __future__ import annotations

import functools
import hashlib

import jax.numpy as jnp
import numpy as np
from flax import struct

from scope_jax.world.compiled import World, default_book, default_world
from scope_jax.world.recipes import RecipeBook, display_name

PAD, BOS, EOS, UNK, NUM = 0, 1, 2, 3, 4
CRAFT, GET, USING, INVENTORY, COMMA = 5, 6, 7, 8, 9
SPECIALS = ("<pad>", "<bos>", "<eos>", "<unk>", "<num>")
GRAMMAR = ("craft", "get", "using", "inventory", ",")
FIRST_NUMBER = len(SPECIALS) + len(GRAMMAR)
MAX_NUMBER = 256  # counts above this are written as <num> with a side value
MAX_NAME_WORDS = 5  # longest item or tag name (measured: 5 words)
NAME_HASH_BITS = 11  # 2**11 buckets of the name hash table, for ~700 names
NAME_BUCKET_SIZE = 4  # names one bucket can hold (a lookup verifies all of them)
_FIRST_MULTIPLIER = 0x9E3779B1  # where the search for a hash multiplier starts


@struct.dataclass
class Tables:
    """Arrays for parsing and rendering in JAX. Names: items first (index = item index),
    then tags (index = I + tag index)."""

    number_value: jnp.ndarray  # [V] int32: the value of a number token, -1 otherwise
    name_words: jnp.ndarray  # [N, MAX_NAME_WORDS] int32 token ids, PAD padded
    name_length: jnp.ndarray  # [N] int32
    command_tokens: jnp.ndarray  # [C, Lc] int32: each command rendered
    command_length: jnp.ndarray  # [C] int32
    # Name lookup by hash (`scope_jax.text.parse.lookup_name`): bucket -> its names.
    name_hash_table: jnp.ndarray = None  # [2**NAME_HASH_BITS, NAME_BUCKET_SIZE] int32, -1 pad
    name_hash_multiplier: jnp.ndarray = None  # [] uint32
    n_items: int = struct.field(pytree_node=False, default=0)


def name_hash(words, length, multiplier):
    """Polynomial hash (uint32, wrapping) of a PAD-padded [..., MAX_NAME_WORDS] word window
    and its length, and its bucket in the name hash table. Works on numpy and jax arrays
    alike (the same arithmetic builds the table and looks names up)."""
    xp = jnp if isinstance(words, jnp.ndarray) else np
    h = xp.asarray(length).astype(xp.uint32)
    m = xp.asarray(multiplier).astype(xp.uint32)
    for k in range(MAX_NAME_WORDS):
        h = h * m + words[..., k].astype(xp.uint32)
    h = h * m  # mix the last word into the high bits the bucket is taken from
    return (h >> xp.uint32(32 - NAME_HASH_BITS)).astype(xp.int32)


def _name_hash_table(name_words: np.ndarray, name_length: np.ndarray) -> tuple[int, np.ndarray]:
    """A multiplier for which no bucket gets more than NAME_BUCKET_SIZE names, and the
    table bucket -> its names (-1 padded). Deterministic: the first multiplier that works
    in a fixed sequence. A lookup compares the window with every name of its bucket, so
    a window that is no name never matches one."""
    for attempt in range(10_000):
        multiplier = (_FIRST_MULTIPLIER + 2 * attempt) % 2**32
        with np.errstate(over="ignore"):
            buckets = name_hash(name_words, name_length, multiplier)
        if np.bincount(buckets).max() <= NAME_BUCKET_SIZE:
            table = np.full((2**NAME_HASH_BITS, NAME_BUCKET_SIZE), -1, np.int32)
            fill = np.zeros(2**NAME_HASH_BITS, np.int32)
            for name, bucket in enumerate(buckets):
                table[bucket, fill[bucket]] = name
                fill[bucket] += 1
            return multiplier, table
    raise ValueError("no name hash multiplier spreads the names over the buckets")


class Tokenizer:
    """Token strings <-> ids, and the JAX tables, for one recipe book."""

    def __init__(self, book: RecipeBook, world: World | None = None):
        self.book = book
        words = sorted({w for n in book.items + book.tags for w in display_name(n).split(" ")})
        numbers = [str(k) for k in range(MAX_NUMBER + 1)]
        self.vocab: tuple[str, ...] = SPECIALS + GRAMMAR + tuple(numbers) + tuple(words)
        self.index = {w: k for k, w in enumerate(self.vocab)}
        self.name_word_ids = frozenset(self.index[w] for w in words)
        self.world = world

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    @functools.cached_property
    def fingerprint(self) -> str:
        """A short hash of the vocabulary, recorded in datasets and checkpoints."""
        return hashlib.sha256("\n".join(self.vocab).encode()).hexdigest()[:16]

    def number(self, value: int) -> int:
        return FIRST_NUMBER + value if 0 <= value <= MAX_NUMBER else NUM

    def word(self, word: str) -> int:
        return self.index.get(word, UNK)

    def name_tokens(self, name: str) -> list[int]:
        """Token ids of an item/tag display name; anything the world could not name
        (an unknown word, an empty word from doubled spaces) becomes a single <unk>."""
        words = name.split(" ")
        ids = [self.index.get(w, UNK) for w in words]
        if any(i not in self.name_word_ids for i in ids):
            return [UNK]
        return ids

    def encode(self, text: str) -> list[int]:
        """Plain whitespace word split (commas split off) -> ids; for rendering-style text
        such as commands. Actions typed by a user go through `scope_jax.text.lexer`."""
        ids = []
        for word in text.replace(",", " , ").split():
            ids.append(self.number(int(word)) if word.isdigit() else self.word(word))
        return ids

    def decode(self, ids, values=None) -> str:
        """Ids -> text, stopping at <eos>/<pad>; <num> shows its side value if given."""
        out = []
        for k, i in enumerate(np.asarray(ids).tolist()):
            if i in (PAD, EOS):
                break
            if i == BOS:
                continue
            if i == NUM and values is not None:
                out.append(str(int(np.asarray(values)[k])))
            else:
                out.append(self.vocab[i])
        return " ".join(out).replace(" ,", ",")

    @functools.cached_property
    def tables(self) -> Tables:
        book = self.book
        number_value = np.full(self.vocab_size, -1, np.int32)
        number_value[FIRST_NUMBER : FIRST_NUMBER + MAX_NUMBER + 1] = np.arange(MAX_NUMBER + 1)
        names = [display_name(n) for n in book.items + book.tags]
        name_words = np.zeros((len(names), MAX_NAME_WORDS), np.int32)
        name_length = np.zeros(len(names), np.int32)
        for k, name in enumerate(names):
            ids = [self.index[w] for w in name.split(" ")]
            if len(ids) > MAX_NAME_WORDS:
                raise ValueError(f"name {name!r} has more than {MAX_NAME_WORDS} words")
            name_words[k, : len(ids)] = ids
            name_length[k] = len(ids)
        encoded = [self.encode(c) for c in book.commands]
        width = max(len(e) for e in encoded)
        command_tokens = np.zeros((len(encoded), width), np.int32)
        command_length = np.zeros(len(encoded), np.int32)
        for k, ids in enumerate(encoded):
            command_tokens[k, : len(ids)] = ids
            command_length[k] = len(ids)
        multiplier, hash_table = _name_hash_table(name_words, name_length)
        return Tables(
            number_value=jnp.asarray(number_value),
            name_words=jnp.asarray(name_words),
            name_length=jnp.asarray(name_length),
            command_tokens=jnp.asarray(command_tokens),
            command_length=jnp.asarray(command_length),
            name_hash_table=jnp.asarray(hash_table),
            name_hash_multiplier=jnp.asarray(multiplier, jnp.uint32),
            n_items=len(book.items),
        )


@functools.lru_cache(maxsize=4)
def default_tokenizer(order: str = "descending") -> Tokenizer:
    return Tokenizer(default_book(order), default_world(order))
