"""Memoised builders of jitted programs, so the same program is compiled once per process."""

from __future__ import annotations

import functools


def _memo_key(value):
    try:
        hash(value)
    except TypeError:
        return ("id", id(value))
    return ("value", value)


def cached_by_identity(build):
    """Memoise `build(*args, **kwargs)`: hashable arguments by value, the others (the world and the
    token tables: pytrees of arrays, built once per process) by identity. The arguments are
    kept alive with the result, so an id is never reused for another object."""
    memo = {}

    @functools.wraps(build)
    def cached(*args, **kwargs):
        key = tuple(_memo_key(a) for a in args) + tuple(
            (name, _memo_key(value)) for name, value in sorted(kwargs.items())
        )
        if key not in memo:
            memo[key] = ((args, kwargs), build(*args, **kwargs))
        return memo[key][1]

    return cached
