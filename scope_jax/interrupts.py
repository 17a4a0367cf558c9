"""Ctrl-C and SIGTERM as a small state machine, so that stopping a run never corrupts it.

Raising `KeyboardInterrupt` wherever the signal happens to land is what Python does by
default; inside a JAX computation, an XLA compilation or an orbax write that can leave a
half-written checkpoint folder, a crashed interpreter (XLA threads still running at
shutdown) or a checkpoint write that orbax cannot finish.  Here a signal is handled by
what the process is doing when it arrives:

    ARMED      `handling()` is on, no loop is listening: the signal raises
               `KeyboardInterrupt` at once (nothing is being written).
    LISTENING  inside `listening()` (a training or CEM loop): the signal only sets a flag;
               the loop calls `check()` between steps, which raises `Interrupted` there.
               A second signal before that check raises at once (the user insists).
    CRITICAL   inside `critical()` (a checkpoint write): every signal is held back until
               the write has finished, then acts as in the state around it.

Without `handling()` (library use, tests) signals keep Python's default behaviour and
`check()` only sees `request()`, so pure functions and loops behave as before.
"""

from __future__ import annotations

import contextlib
import signal
import threading

# The exit status of a process stopped by SIGINT, by the shell's convention (128 + 2).
EXIT_STATUS = 130


class Interrupted(KeyboardInterrupt):
    """Raised by `check()` at a safe point after SIGINT/SIGTERM (a KeyboardInterrupt, so
    code that already stops on Ctrl-C stops on it too)."""


_lock = threading.RLock()
_listening = 0  # nesting depth of `listening()`
_critical = 0  # nesting depth of `critical()`
_requested: str | None = None  # the signal that asked to stop, until `clear()`
_held: str | None = None  # a signal that arrived during a critical section


def _name(signum) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return str(signum)


def _handler(signum, _frame) -> None:
    global _requested, _held
    name = _name(signum)
    with _lock:
        if _critical:
            _held = _held or name
            return
        if _listening and _requested is None:
            _requested = name
            return
    raise KeyboardInterrupt(name)


@contextlib.contextmanager
def handling():
    """Route SIGINT and SIGTERM through the state machine for the duration (main thread
    only; elsewhere, a no-op).  Restores the previous handlers on exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextlib.contextmanager
def listening():
    """A loop that calls `check()` between its steps runs inside this: a signal then waits
    for that check instead of landing inside a step."""
    global _listening
    with _lock:
        _listening += 1
    try:
        yield
    finally:
        with _lock:
            _listening -= 1


@contextlib.contextmanager
def critical():
    """Hold every signal back until the block (a checkpoint write) has finished; a held
    signal then stops the process as it would have on arrival."""
    global _critical, _held, _requested
    with _lock:
        _critical += 1
    try:
        yield
    finally:
        with _lock:
            _critical -= 1
            held, outermost = _held, _critical == 0
            if outermost:
                _held = None
        if outermost and held is not None:
            with _lock:
                if _listening and _requested is None:
                    _requested = held
                    held = None
            if held is not None:
                raise KeyboardInterrupt(held)


def request(name: str = "SIGINT") -> None:
    """Ask the listening loops to stop at their next `check()` (what a signal does; also
    for tests and for code that embeds the pipeline)."""
    global _requested
    with _lock:
        _requested = _requested or name


def requested() -> str | None:
    """The name of the signal that asked to stop, or None."""
    return _requested


def check() -> None:
    """Raise `Interrupted` if a stop was asked for: call between steps of a loop, where
    everything finished is saved and nothing is half done."""
    name = _requested
    if name is not None:
        raise Interrupted(f"{name}: stopped between steps")


def safe_point(save=None) -> None:
    """`check()` for a loop with unsaved progress: on a stop request, call `save()` (a
    checkpoint of the state reached; None when it is already saved) and then raise."""
    if _requested is not None:
        if save is not None:
            with critical():
                save()
        check()


def steps(iterable, save=None):
    """Iterate a loop's steps while listening: before each step, a stop request calls
    `save()` (which checkpoints the state reached if it is not saved yet) and raises
    `Interrupted`.  `for i in interrupts.steps(range(n), save):` is all a loop needs."""
    with listening():
        for item in iterable:
            safe_point(save)
            yield item


def clear() -> None:
    """Forget a stop request (the CLI after it has reported one; tests)."""
    global _requested, _held
    with _lock:
        _requested = _held = None
