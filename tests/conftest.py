# ruff: noqa: E402  (the imports follow the XLA_FLAGS line below)
import atexit
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading

# The suite is bound by XLA compilation, not by running what it compiles (measured on one
# CEM iteration program: LLVM at -O0 compiles it in 30 s instead of 52 s and runs it in
# 0.26 s instead of 0.19 s; the whole suite 38 CPU-minutes instead of 47).  The tests
# check what the programs compute, which does not depend on how hard LLVM optimises the
# machine code, so they compile at -O0; the HLO passes, which decide the program's
# structure, stay on.  (What -O0 does change is whether a * x + b * y is fused into one
# multiply-add: a test that compares floats of two formulas bit for bit is wrong anyway.)
# For the same reason the fusions are compiled by XLA's classic LLVM emitters, not its
# MLIR fusion emitters (`--xla_cpu_use_fusion_emitters=false`): most of a program's compile
# time was the MLIR pass pipelines each fusion runs (measured on one manager CEM iteration
# at -O0: 24.5 CPU-s with them, 12.2 without; its model setup, mostly eager ops each
# compiled alone, 21.7 -> 16.5).
# Set before JAX starts its backend; the subprocesses (smoke runs, sharded check) inherit it.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + TEST_XLA_FLAGS).strip()

import jax  # after XLA_FLAGS, which JAX reads when its backend starts
import pytest

from scope_jax.reference import reference_env, reference_tree
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.world.compiled import default_book, default_world

# One persistent XLA compilation cache for the session: the suite compiles the same
# programs many times (every `scope-jax run` of the end-to-end tests compiles each stage
# afresh), and a cached executable is the same program, so results are unchanged
# (measured: the second smoke run in a process 38 s instead of 275 s).
_XLA_CACHE = tempfile.mkdtemp(prefix="scope-jax-xla-")
atexit.register(shutil.rmtree, _XLA_CACHE, True)
jax.config.update("jax_compilation_cache_dir", _XLA_CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

ADAPT_FILE = "../shared/data/adapt_textcraft_test200.jsonl"


@pytest.fixture(scope="session")
def book():
    return default_book()


@pytest.fixture(scope="session")
def world():
    return default_world()


@pytest.fixture(scope="session")
def tokenizer():
    return default_tokenizer()


@pytest.fixture(scope="session")
def ref_tree():
    """The reference CraftingTree over the same (descending) file order, never reset."""
    return reference_tree()


@pytest.fixture()
def ref_env():
    """A fresh reference env per test (its reset mutates the tree)."""
    return reference_env()


@pytest.fixture(scope="session")
def adapt_path():
    import os

    here = os.path.dirname(__file__)
    path = os.path.normpath(os.path.join(here, "..", ADAPT_FILE))
    if not os.path.exists(path):
        pytest.skip(f"ADaPT task file not found at {path}")
    return path


@pytest.fixture(scope="session")
def smoke_run(request, tmp_path_factory):
    """A finished `scope-jax run --preset smoke` folder, built once per session for every
    module that reads one (tests copy it before changing anything in it).

    In one pytest process: built by a `scope-jax run` in its own process, started when
    collection selects a test that needs it (`pytest_collection_finish`): it runs on the
    core the rest of the suite leaves idle, and the tests that read it run last
    (`pytest_collection_modifyitems`).  Its XLA cache is the session's, so what it
    compiled is not compiled again here.  Under pytest-xdist (the README's command): built
    in the worker that runs the smoke-run group, first in its queue."""
    started = getattr(request.config, "_smoke_run", None)
    if started is not None:
        return _finished_run(*started)
    # Under pytest-xdist, or selected in a way the hooks did not see: run it here, in this
    # worker (whose other smoke-run tests then find its programs compiled), and start the
    # second run in its own process as soon as this one is done.
    out = _run_here(tmp_path_factory, "smoke")
    if getattr(request.config, "_wants_second_smoke_run", False):
        request.config._second_smoke_run = _start_smoke_run()
    return out


@pytest.fixture(scope="session")
def second_smoke_run(request, smoke_run, tmp_path_factory):
    """Another `scope-jax run --preset smoke` from scratch (the data too), in a process of
    its own, started when the first has finished: what a same-seed determinism test
    compares with `smoke_run`. It runs on the core the suite leaves idle, from the
    session's XLA cache."""
    started = getattr(request.config, "_second_smoke_run", None)
    if started is None:
        return _run_here(tmp_path_factory, "smoke-again")
    return _finished_run(*started)


def _run_here(tmp_path_factory, name: str) -> str:
    """A smoke run in this process (when the collection hooks started none)."""
    from scope_jax.cli import main

    out = str(tmp_path_factory.mktemp("run") / name)
    assert main(["run", "--preset", "smoke", "--out", out, "--quiet"]) == 0
    return out


def _finished_run(process, out: str) -> str:
    process.wait(timeout=1800)
    with open(out + ".stderr", errors="replace") as fp:
        assert process.returncode == 0, fp.read()[-3000:]
    return out


def _uses_smoke_run(item) -> int:
    names = getattr(item, "fixturenames", ())
    return 2 if "second_smoke_run" in names else int("smoke_run" in names)


def _xdist_worker(config) -> bool:
    """Whether this process is a pytest-xdist worker (`pytest -n 2 --dist loadgroup`)."""
    return hasattr(config, "workerinput")


def pytest_collection_modifyitems(session, config, items):
    if not _xdist_worker(config):
        # The smoke runs' readers last (order otherwise kept), so that their processes
        # have the rest of the suite's time to finish in.
        items.sort(key=_uses_smoke_run)
        return
    # Under pytest-xdist each module is one group (its module fixtures are built once, in
    # one worker) and the smoke runs' readers are one group, first: its worker builds the
    # smoke run while the other works through the modules; the readers of the second run,
    # last in the group, give that run the first group's time to finish in.
    for item in items:
        group = "smoke-run" if _uses_smoke_run(item) else item.module.__name__
        item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=lambda item: (not _uses_smoke_run(item), _uses_smoke_run(item) == 2))


class _After:
    """A process started by `start()` once `first` has ended (from a thread), so that two
    background runs take turns on the idle core instead of sharing it with the suite."""

    def __init__(self, first: subprocess.Popen, start):
        self.process = None
        self._cancelled = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(first, start), daemon=True)
        self._thread.start()

    def _run(self, first, start):
        first.wait()
        if not self._cancelled.is_set():
            self.process = start()

    def wait(self, timeout=None):
        self._thread.join(timeout)
        return self.process.wait(timeout)

    @property
    def returncode(self):
        return None if self.process is None else self.process.returncode

    def stop(self):
        """At exit: start nothing more and end what was started (`first` is ended by its
        own handler)."""
        self._cancelled.set()
        if self.process is not None:
            _stop(self.process)


def _start_smoke_run(out: str | None = None) -> tuple[subprocess.Popen, str]:
    out = out or os.path.join(tempfile.mkdtemp(prefix="scope-jax-smoke-"), "smoke")
    atexit.register(shutil.rmtree, os.path.dirname(out), True)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(
        os.environ,
        PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""),
        JAX_COMPILATION_CACHE_DIR=_XLA_CACHE,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1",
    )
    command = [sys.executable, "-m", "scope_jax.cli", "run", "--preset", "smoke", "--out", out,
               "--quiet"]  # fmt: skip
    # stderr to a file, not a pipe: a pipe nobody reads until the end could fill and stall it.
    with open(out + ".stderr", "w") as err:
        process = subprocess.Popen(command, env=env, cwd=root, stdout=subprocess.DEVNULL,
                                   stderr=err)  # fmt: skip
    atexit.register(_stop, process)  # a session cut short leaves no run behind
    return process, out


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()
        process.wait()


# The 4-device check of tests/test_parallel.py runs in its own process (the device count
# is fixed when JAX starts) and is mostly XLA compilation on one core: started as soon as
# collection selects it, it runs beside the rest of the suite on the other core instead
# of adding its minute or two to the wall time.  `sharded_findings` waits for it.
SHARDED_CHECK = os.path.join(os.path.dirname(__file__), "helpers", "sharded_check.py")


def _start_sharded_check() -> subprocess.Popen:
    flags = os.environ["XLA_FLAGS"] + " --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags)
    return subprocess.Popen([sys.executable, SHARDED_CHECK], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def pytest_collection_finish(session):
    if session.config.option.collectonly:  # nothing will run: start nothing
        return
    if _xdist_worker(session.config):
        # Every worker collects every test, so a process started here would be started
        # once per worker: the worker that runs the smoke-run group builds it (fixture
        # `smoke_run`), the one that runs tests/test_parallel.py the sharded check.
        session.config._wants_second_smoke_run = any(
            _uses_smoke_run(item) == 2 for item in session.items
        )
        return
    if any(item.nodeid.startswith("tests/test_parallel.py") for item in session.items):
        session.config._sharded_check = _start_sharded_check()
    uses = {_uses_smoke_run(item) for item in session.items}
    if uses & {1, 2}:
        session.config._smoke_run = _start_smoke_run()
    if 2 in uses:
        first = session.config._smoke_run[0]
        out = os.path.join(tempfile.mkdtemp(prefix="scope-jax-smoke-"), "smoke-again")
        later = _After(first, lambda: _start_smoke_run(out)[0])
        atexit.register(later.stop)
        session.config._second_smoke_run = (later, out)


@pytest.fixture(scope="session")
def sharded_findings(request):
    process = getattr(request.config, "_sharded_check", None)
    if process is None:  # selected in a way the hook did not see: run it now
        process = _start_sharded_check()
    out, err = process.communicate(timeout=900)
    assert process.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])
