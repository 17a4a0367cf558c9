"""The parser's name lookup written plainly: the oracle that `parse.lookup_name` must equal.

`parse.lookup_name` hashes the window of words and compares it only with the few names
in its hash bucket.  `baseline_lookup_name` states the rule directly, as the code read
before that performance pass: the window compared with every item and tag name.  Both
must give the same index for every window (tests/test_env_fast_paths.py); it lives in
`text`, next to the parser, because the env layer sits below the text layer.
"""

from __future__ import annotations

import jax.numpy as jnp

from scope_jax.text.tokenizer import MAX_NAME_WORDS, PAD, Tables


def baseline_lookup_name(tables: Tables, tokens, start, length):
    """Index of the name (items, then tags) written at tokens[start:start+length], or -1:
    the window of words compared with every name."""
    offsets = jnp.arange(MAX_NAME_WORDS)
    positions = jnp.clip(start + offsets, 0, tokens.shape[0] - 1)
    window = jnp.where(offsets < length, tokens[positions], PAD)
    hit = (tables.name_length == length) & jnp.all(tables.name_words == window[None, :], axis=1)
    found = jnp.any(hit) & (length >= 1) & (length <= MAX_NAME_WORDS)
    return jnp.where(found, jnp.argmax(hit), -1).astype(jnp.int32)
