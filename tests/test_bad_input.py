"""Faults and bad input: every case is refused with a message naming the bad item and
exit status 2 (or the interrupt status 130), never a traceback, and no finished file of a
run is changed.

The CLI cases are tables: each row is (argv, the message expected on stderr), run against
a copy of one finished smoke run (`smoke_run`, built once per session) where a row needs
one.  The functional-API cases check the env's own validation (BAD_COUNT, reset seeds side
by side with the reference); the interrupt cases check the state machine of
`scope_jax.interrupts` in training loops and checkpoint writes.
"""

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax import interrupts
from scope_jax.cli import main
from scope_jax.env import core
from scope_jax.env.tasks import parse_task_lines
from scope_jax.env.types import COUNT_MAX, Action, ActionKind, Outcome, Task
from scope_jax.models import preset
from scope_jax.pipeline.graph import RESULT
from scope_jax.reference import reference_env
from scope_jax.text.textenv import TextCraftEnv
from scope_jax.training import checkpoint as C
from scope_jax.training import fit, make_training
from scope_jax.training.synthetic import synthetic_batch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOOD_LINE = '{"goal": "oak planks", "commands": ["craft 4 oak planks using 1 oak logs"]}\n'


def _snapshot(folder) -> dict[str, str]:
    """sha256 of every file under `folder` (a run's finished work, byte for byte)."""
    found = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as fp:
                found[os.path.relpath(path, folder)] = hashlib.sha256(fp.read()).hexdigest()
    return found


def _latest_step_dir(run, stage) -> str:
    directory = os.path.join(run, stage, "checkpoints")
    return os.path.join(directory, str(C.latest_checkpoint_step(directory)))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Small bad inputs, made once: a folder, a regular file, an empty task file."""
    base = tmp_path_factory.mktemp("inputs")
    (base / "a_folder").mkdir()
    (base / "a_file.txt").write_text("finished work\n")
    (base / "empty.jsonl").write_text("")
    (base / "blank.jsonl").write_text("\n  \n")
    (base / "good.jsonl").write_text(GOOD_LINE)
    (base / "all_bad.jsonl").write_text('{"goal": "unobtainium", "commands": []}\n')
    return base


# ----------------------------------------------------------------------------------------
# The CLI checks its arguments before any work (no finished run needed)
# ----------------------------------------------------------------------------------------

# argv with {d} = the inputs folder, and the message stderr must hold.
BEFORE_ANY_WORK = [
    (["eval", "--checkpoint", "{d}/no_run", "--tasks", "{d}/good.jsonl", "--out",
      "{d}/a_file.txt"], "--out {d}/a_file.txt is a file, not a folder"),
    (["eval", "--checkpoint", "{d}/no_run", "--tasks", "{d}/a_folder"],
     "--tasks {d}/a_folder is a folder; give a JSONL task file"),
    (["eval", "--checkpoint", "{d}/no_run", "--tasks", "{d}/missing.jsonl"],
     "task file not found: {d}/missing.jsonl"),
    (["eval", "--checkpoint", "{d}/no_run", "--tasks", "{d}/good.jsonl", "--out",
      "{d}/a_file.txt/sub"], "{d}/a_file.txt is a file, so the folder cannot be made"),
    (["run", "--preset", "smoke", "--out", "{d}/a_file.txt", "--quiet"],
     "--out {d}/a_file.txt is a file, not a folder"),
    (["trace", "--checkpoint", "{d}/no_run", "--tasks", "{d}/a_folder"],
     "--tasks {d}/a_folder is a folder"),
    (["play", "--tasks", "{d}/a_folder"], "--tasks {d}/a_folder is a folder"),
    (["play", "--tasks", "{d}/empty.jsonl"], "it holds no task lines"),
    (["play", "--tasks", "{d}/blank.jsonl"], "it holds no task lines"),
    (["plan", "--tasks", "{d}/a_folder"], "--tasks {d}/a_folder is a folder"),
    (["plan", "--tasks", "{d}/good.jsonl", "--out", "{d}/a_file.txt"],
     "--out {d}/a_file.txt is a file, not a folder"),
    (["eval", "--checkpoint", "{d}/a_folder", "--tasks", "{d}/good.jsonl"],
     "is not a run folder (no run.json)"),
    # The planner's own loader: a file with no loadable line is named with each line's
    # reason (it ended in a TypeError from stacking no tasks).
    (["plan", "--tasks", "{d}/empty.jsonl", "--out", "{d}/plan_out"], "holds no task lines"),
    (["plan", "--tasks", "{d}/all_bad.jsonl", "--out", "{d}/plan_out"],
     "no task could be loaded:\n  {d}/all_bad.jsonl:1: unknown goal 'unobtainium'"),
]  # fmt: skip


@pytest.mark.parametrize("argv, message", BEFORE_ANY_WORK, ids=lambda v: str(v)[:60])
def test_bad_arguments_are_refused_before_any_work(inputs, capsys, argv, message):
    before = _snapshot(inputs)
    argv = [a.format(d=inputs) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message.format(d=inputs) in err, err
    assert "Traceback" not in err
    assert _snapshot(inputs) == before  # the regular file given as --out is untouched


@pytest.mark.parametrize("argv, message", [
    (["run", "--devices", "0"], "argument --devices: expected an integer >= 1, got 0"),
    (["run", "--devices", "-2"], "argument --devices: expected an integer >= 1, got -2"),
    (["plan", "--tasks", "x.jsonl", "--max-steps", "0"],
     "argument --max-steps: expected an integer >= 1, got 0"),
    (["data", "--seed", "abc"], "argument --seed: expected an integer, got 'abc'"),
])  # fmt: skip
def test_bad_argument_values_are_named_by_argparse(capsys, argv, message):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_make_mesh_names_a_device_count_below_one():
    from scope_jax.errors import ConfigError
    from scope_jax.parallel import make_mesh

    with pytest.raises(ConfigError, match="--devices 0: give at least 1 device"):
        make_mesh(0)


# ----------------------------------------------------------------------------------------
# A finished run, damaged or given bad inputs: eval and trace
# ----------------------------------------------------------------------------------------


@pytest.fixture()
def run_copy(smoke_run, tmp_path):
    """A copy of the session's finished smoke run, free to damage."""
    copy = str(tmp_path / "run")
    shutil.copytree(smoke_run, copy, symlinks=True)
    return copy


def _remove_metadata(run, stage):
    path = os.path.join(_latest_step_dir(run, stage), "state", "_METADATA")
    os.remove(path)
    return path


def _truncate_data(run, stage):
    """Halve the data file of the checkpoint's array store (`state/d/`, what every read of
    an array goes through; halving some per-process files leaves what is read intact)."""
    data = os.path.join(_latest_step_dir(run, stage), "state", "d")
    path = max((os.path.join(data, f) for f in os.listdir(data)), key=os.path.getsize)
    with open(path, "r+b") as fp:
        fp.truncate(os.path.getsize(path) // 2)
    return path


DAMAGE = {"metadata removed": _remove_metadata, "data truncated": _truncate_data}


@pytest.mark.parametrize("command", ["eval", "trace"])
@pytest.mark.parametrize("damage", sorted(DAMAGE))
@pytest.mark.parametrize("stage", ["autoencoder", "manager_cem"])
def test_a_damaged_checkpoint_is_named_with_what_to_do(run_copy, inputs, capsys, command,
                                                       damage, stage):  # fmt: skip
    step_dir = _latest_step_dir(run_copy, stage)
    damaged = DAMAGE[damage](run_copy, stage)
    before = _snapshot(run_copy)
    argv = [command, "--checkpoint", run_copy, "--tasks", str(inputs / "good.jsonl")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"error: damaged checkpoint {step_dir}" in err, err
    if damage == "metadata removed":
        assert f"{damaged} is missing" in err
    else:
        assert f"({damaged}): cannot be read" in err
    # The advice deletes the damaged stage only, never the run or another stage.
    assert (f"delete {os.path.join(run_copy, stage)} and rerun `scope-jax run --preset smoke "
            f"--seed 0 --subgoals llm --out {run_copy}`") in err  # fmt: skip
    assert err.count("delete ") == 1
    assert _snapshot(run_copy) == before  # nothing else changed, no eval output written


def test_eval_of_an_empty_task_file_gives_a_reason(run_copy, inputs, capsys):
    before = _snapshot(run_copy)
    assert main(["eval", "--checkpoint", run_copy, "--tasks", str(inputs / "empty.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "no task could be loaded:\n  the file holds no task lines (it is empty or blank)" in err
    assert _snapshot(run_copy) == before


def test_eval_of_a_run_missing_a_stage_result_says_how_to_finish_it(run_copy, inputs, capsys):
    os.remove(os.path.join(run_copy, "manager", RESULT))
    before = _snapshot(run_copy)
    assert main(["eval", "--checkpoint", run_copy, "--tasks", str(inputs / "good.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "stage(s) manager have no result; finish it with `scope-jax run --preset smoke" in err
    assert _snapshot(run_copy) == before


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"preset": "quick"}, "run.json does not describe the run in"),
        ({"seed": 5}, "seed: run.json implies 5, the trained stages have 0"),
        ({"preset": "gigantic"}, "unknown preset 'gigantic'"),
    ],
)
@pytest.mark.parametrize("command", ["eval", "trace"])
def test_an_edited_run_json_is_named_as_the_cause(run_copy, inputs, capsys, edit, message,
                                                  command):  # fmt: skip
    """The trained stages are intact: the advice is to restore run.json, never to delete."""
    path = os.path.join(run_copy, "run.json")
    with open(path) as fp:
        identity = json.load(fp)
    with open(path, "w") as fp:
        json.dump({**identity, **edit}, fp)
    before = _snapshot(run_copy)
    argv = [command, "--checkpoint", run_copy]
    argv += ["--tasks", str(inputs / "good.jsonl")] if command == "eval" else []
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "run.json" in err and "delete" not in err
    assert "Traceback" not in err
    assert _snapshot(run_copy) == before


def test_eval_out_a_file_inside_a_finished_run_changes_nothing(run_copy, inputs, capsys):
    out = os.path.join(run_copy, "results.json")  # a finished file given as --out
    before = _snapshot(run_copy)
    argv = ["eval", "--checkpoint", run_copy, "--tasks", str(inputs / "good.jsonl")]
    assert main(argv + ["--out", out]) == 2
    assert f"error: --out {out} is a file, not a folder" in capsys.readouterr().err
    assert _snapshot(run_copy) == before


# ----------------------------------------------------------------------------------------
# Checkpoints: unfinished writes never survive; a write is not cut by a signal
# ----------------------------------------------------------------------------------------


# The small configs of tests/test_training.py, so the compiled steps are shared.
V = 40
VOCAB = ["<pad>", "<bos>", "<eos>", "<unk>"] + [f"w{i}" for i in range(4, V)]
AE_CFG = dataclasses.replace(preset("quick", V).autoencoder, max_len=8)
POLICY_CFG = dataclasses.replace(preset("quick", V).employee, max_commands=6, max_len=8,
                                 learning_rate=1e-3)  # fmt: skip


def _equal_trees(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(x, y), a, b)))


def _records(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [{k: v for k, v in json.loads(line).items() if k != "elapsed_s"} for line in f]


def _tiny_state():
    training = make_training(AE_CFG)
    return training.init(jax.random.key(0)), AE_CFG, VOCAB


def test_a_leftover_temporary_checkpoint_folder_is_removed_on_open(tmp_path):
    state, config, vocab = _tiny_state()
    C.save_checkpoint(tmp_path, state, config=config, vocabulary=vocab)
    stray = tmp_path / "7.orbax-checkpoint-tmp-1734300000"
    (stray / "state").mkdir(parents=True)
    (stray / "state" / "half_written").write_bytes(b"\0" * 10)
    assert C.latest_checkpoint_step(tmp_path) == 0
    assert not stray.exists()
    assert sorted(os.listdir(tmp_path)) == ["0"]


def test_a_signal_during_a_checkpoint_write_waits_for_the_write(tmp_path, monkeypatch):
    """SIGINT arrives inside `save_checkpoint` (while orbax writes): the write completes,
    then the interrupt is raised; the step restores whole and no temporary folder is left."""
    import orbax.checkpoint as ocp

    state, config, vocab = _tiny_state()
    json_save = ocp.args.JsonSave

    def signalling(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler has run by now: it must only have held the signal
        return json_save(*args, **kwargs)

    monkeypatch.setattr(ocp.args, "JsonSave", signalling)
    with interrupts.handling(), pytest.raises(KeyboardInterrupt):
        C.save_checkpoint(tmp_path, state, config=config, vocabulary=vocab)
    monkeypatch.setattr(ocp.args, "JsonSave", json_save)
    assert sorted(os.listdir(tmp_path)) == ["0"]
    restored, _ = C.restore_checkpoint(tmp_path, state, config=config, vocabulary=vocab)
    assert _equal_trees(restored.params, state.params)


def test_handling_installs_and_restores_the_signal_handlers():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with interrupts.handling():
        assert all(signal.getsignal(s) is interrupts._handler for s in before)
    assert {s: signal.getsignal(s) for s in before} == before


def test_a_signal_outside_any_loop_stops_at_once_and_one_in_a_loop_waits():
    with interrupts.handling():
        with pytest.raises(KeyboardInterrupt):  # ARMED: nothing is listening
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)
        done = []
        with pytest.raises(interrupts.Interrupted):
            for step in interrupts.steps(range(5)):
                done.append(step)
                if step == 2:
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.05)  # the handler has run: it only set the flag
                    done.append("step 2 finished")
        interrupts.clear()
    assert done == [0, 1, 2, "step 2 finished"]


# ----------------------------------------------------------------------------------------
# Interrupted training loops stop between steps and resume bit for bit
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("how", ["request", "SIGINT", "SIGTERM"])
def test_an_interrupted_fit_saves_the_step_reached_and_resumes_exactly(tmp_path, how):
    """The stop comes at step 10 (checkpoints every 4: 8 and 12): the loop stops before
    step 11, checkpointing step 10 first, and a resumed fit ends as an uninterrupted one."""
    training = make_training(POLICY_CFG)
    data = synthetic_batch("employee", POLICY_CFG, 0, batch_size=24)
    kwargs = dict(epochs=3, seed=3, batch_size=4, vocabulary=VOCAB, progress=False,
                  checkpoint_every=4)  # fmt: skip
    reference, _ = fit(training, data, run_dir=tmp_path / "reference", **kwargs)
    seen = []

    def stop_at_10(step, metrics):
        seen.append(step)
        if step == 10:
            if how == "request":
                interrupts.request()
            else:
                os.kill(os.getpid(), getattr(signal, how))

    run_dir = tmp_path / "interrupted"
    try:
        with interrupts.handling(), pytest.raises(interrupts.Interrupted):
            fit(training, data, run_dir=run_dir, on_step=stop_at_10, **kwargs)
    finally:
        interrupts.clear()
    assert seen[-1] == 10  # stopped between steps 10 and 11, not inside one
    assert C.checkpoint_steps(run_dir / "checkpoints") == [8, 10]
    resumed, history = fit(training, data, run_dir=run_dir, **kwargs)
    assert _equal_trees(resumed.params, reference.params)
    assert _equal_trees(resumed.opt_state, reference.opt_state)
    assert _records(run_dir) == _records(tmp_path / "reference")


# ----------------------------------------------------------------------------------------
# Fault injection: a run stopped inside a stage or inside a checkpoint write resumes to
# the same results.json, with no stray file
# ----------------------------------------------------------------------------------------


def _files(folder) -> set[str]:
    return {os.path.relpath(os.path.join(r, f), folder)
            for r, _, fs in os.walk(folder) for f in fs}  # fmt: skip


def _layout(folder) -> set[str]:
    """The files of a run, with the data files orbax names at random and splits as it
    goes (in `d/` folders: their names and number vary from write to write) as one
    placeholder per folder."""
    return set(
        os.path.join(os.path.dirname(p), "*") if os.path.basename(os.path.dirname(p)) == "d"
        else p
        for p in _files(folder) if not p.startswith("eval" + os.sep)  # `eval` tests add it
    )  # fmt: skip


def _stray(folder) -> list[str]:
    return sorted(p for p in _files(folder) if "orbax-checkpoint-tmp" in p or ".partial" in p)


@pytest.fixture()
def untrained_autoencoder(smoke_run, tmp_path):
    """A copy of the finished run without its autoencoder stage and results: a rerun trains
    the autoencoder only (every later stage is finished and skipped)."""
    copy = str(tmp_path / "run")
    shutil.copytree(smoke_run, copy, symlinks=True)
    shutil.rmtree(os.path.join(copy, "autoencoder"))
    for name in ("results.json", "results.md", "timings.json"):
        os.remove(os.path.join(copy, name))
    return copy


def _assert_resumes_to_the_finished_run(copy, smoke_run, capsys):
    argv = ["run", "--preset", "smoke", "--out", copy, "--quiet"]
    assert main(argv) == 2  # not resumed silently: --resume is asked for
    assert "autoencoder" in capsys.readouterr().err
    assert main(argv + ["--resume"]) == 0
    with open(os.path.join(copy, "results.json"), "rb") as a:
        with open(os.path.join(smoke_run, "results.json"), "rb") as b:
            assert a.read() == b.read()
    assert _stray(copy) == []
    assert _layout(copy) == _layout(smoke_run)  # the same files: none left over or missing


def test_a_fault_inside_a_checkpoint_write_resumes_to_the_same_results(
    untrained_autoencoder, smoke_run, monkeypatch, capsys
):
    """The autoencoder's second checkpoint write fails after orbax wrote the step into
    its temporary folder and before the rename that completes it (what a kill there
    leaves); the resumed run drops that folder and ends as the finished run did."""
    from orbax.checkpoint._src.path import atomicity

    finalize = atomicity.AtomicRenameTemporaryPath.finalize
    writes = []

    def failing(self, *args, **kwargs):
        final = str(self.get_final())
        if os.path.basename(os.path.dirname(final)) == "checkpoints":  # a whole step
            writes.append(final)
            if len(writes) == 2:
                raise RuntimeError(f"fault injected while writing {final}")
        return finalize(self, *args, **kwargs)

    monkeypatch.setattr(atomicity.AtomicRenameTemporaryPath, "finalize", failing)
    argv = ["run", "--preset", "smoke", "--out", untrained_autoencoder, "--quiet"]
    with pytest.raises(RuntimeError, match="fault injected"):
        main(argv)
    monkeypatch.setattr(atomicity.AtomicRenameTemporaryPath, "finalize", finalize)
    left = _stray(untrained_autoencoder)
    assert left and all("autoencoder" in p for p in left)  # the cut write's folder
    _assert_resumes_to_the_finished_run(untrained_autoencoder, smoke_run, capsys)


def test_sigint_inside_a_training_stage_exits_130_and_resumes_to_the_same_results(
    untrained_autoencoder, smoke_run, monkeypatch, capsys
):
    """SIGINT lands in the middle of the autoencoder's 7th step (when its key is made):
    the step finishes, is checkpointed, and the CLI exits 130 with the resume hint."""
    from scope_jax.training import loops

    step_key = loops.step_key

    def signalling(seed, step):
        if step == 6:
            os.kill(os.getpid(), signal.SIGINT)
        return step_key(seed, step)

    monkeypatch.setattr(loops, "step_key", signalling)
    argv = ["run", "--preset", "smoke", "--out", untrained_autoencoder, "--quiet"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert f"rerun with --resume --out {untrained_autoencoder} to continue" in err
    assert "Traceback" not in err
    monkeypatch.setattr(loops, "step_key", step_key)
    directory = os.path.join(untrained_autoencoder, "autoencoder", "checkpoints")
    assert C.latest_checkpoint_step(directory) == 7  # the step reached was kept
    assert _stray(untrained_autoencoder) == []
    _assert_resumes_to_the_finished_run(untrained_autoencoder, smoke_run, capsys)


# ----------------------------------------------------------------------------------------
# `scope-jax play` and Ctrl-C
# ----------------------------------------------------------------------------------------


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_play_ends_on_ctrl_c_without_a_traceback():
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # A game that does not end is sent SIGABRT, on which faulthandler writes every thread's
    # stack to stderr: the failure then says where it waited (one CI run timed out so).
    env["PYTHONFAULTHANDLER"] = "1"
    # SIGINT at its default in the game, as in a terminal: a runner started in the
    # background (`pytest &`) ignores SIGINT, a child inherits that, and Python then
    # keeps ignoring it (measured: the game ran on for the whole 60 s).
    process = subprocess.Popen([sys.executable, "-m", "scope_jax.cli", "play", "--seed", "3"],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, env=env, cwd=ROOT,
                               preexec_fn=_default_sigint)  # fmt: skip
    out = b""
    deadline = time.monotonic() + 120
    # Wait for the prompt itself (input() writes it just before reading), not a fixed
    # pause: on a loaded machine the game may not be reading yet.
    while b"Ctrl-D ends.\n> " not in out and time.monotonic() < deadline:
        out += process.stdout.read1(4096)
    assert b"Ctrl-D ends.\n> " in out
    # Its output is drained while it is waited for: a child that fills a pipe nobody
    # reads blocks on the write and never exits (a CI run timed out so, status 130 set
    # only once `communicate` had read the pipes).
    drained = {}
    readers = [threading.Thread(target=lambda n=n, f=f: drained.update({n: f.read()}))
               for n, f in (("out", process.stdout), ("err", process.stderr))]  # fmt: skip
    for reader in readers:
        reader.start()
    # The prompt is written just before the game blocks in read(): a SIGINT that lands in
    # between is noted by Python but seen only at its next signal check, which a read that
    # never returns never reaches (a CI run timed out so, once in about ten). In a terminal
    # the user presses Ctrl-C again; here the signal is sent once the game has had a second
    # to block, and again every 10 s while it has not ended.
    time.sleep(1.0)
    # stdin stays open until the process has ended: an end of input would also end the
    # game (status 0), so only the signal can end it here.
    for _ in range(12):
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=10)
            break
        except subprocess.TimeoutExpired:
            pass
    try:
        if process.returncode is None:
            process.send_signal(signal.SIGABRT)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
    finally:
        if process.returncode is None:
            process.kill()
        for reader in readers:
            reader.join(timeout=60)
        process.stdin.close()
    stacks = drained.get("err", b"").decode(errors="replace")
    assert process.returncode == 130, f"status {process.returncode}; stderr:\n{stacks}"
    assert b"Traceback" not in drained["err"], drained["err"].decode()


# ----------------------------------------------------------------------------------------
# The functional API: bad counts are an outcome of their own
# ----------------------------------------------------------------------------------------


def _task(world, goal):
    commands = jnp.full(world.max_commands, -1, jnp.int32)
    return Task(goal=jnp.int32(goal), commands=commands, n_commands=jnp.int32(0))


@pytest.fixture(scope="module")
def one_to_one(book, world):
    """A gettable item and an item crafted from 1 of it alone (`craft 2 yellow dye using 1
    sunflower`)."""
    return book.items.index("minecraft:sunflower"), book.items.index("minecraft:yellow_dye")


def _get(item, count):
    return Action.make(ActionKind.GET, item, count=count)


@pytest.mark.parametrize("held, count, outcome", [
    (0, -5, Outcome.BAD_COUNT),
    (0, -1, Outcome.BAD_COUNT),
    (0, 0, Outcome.GOT),
    (0, COUNT_MAX, Outcome.GOT),
    (COUNT_MAX - 3, 3, Outcome.GOT),
    (COUNT_MAX - 3, 4, Outcome.BAD_COUNT),
    (1, COUNT_MAX, Outcome.BAD_COUNT),
])  # fmt: skip
def test_core_step_refuses_a_negative_or_overflowing_get(world, one_to_one, held, count, outcome):
    source, _ = one_to_one
    state = core.state_from_counts(world, _task(world, one_to_one[1]), jnp.zeros(world.n_items))
    state = state.replace(counts=state.counts.at[source].set(held),
                          present=state.present.at[source].set(held > 0))  # fmt: skip
    step = jax.jit(core.step)
    new, result = step(world, state, _get(source, count))
    assert Outcome(int(result.outcome)) == outcome
    assert bool(result.valid) == (outcome == Outcome.GOT)
    expected = held + count if outcome == Outcome.GOT else held
    assert int(new.counts[source]) == expected  # refused: unchanged, never negative or wrapped
    assert int(new.counts.min()) >= 0


def test_core_step_refuses_a_craft_with_a_negative_input_count(world, one_to_one):
    source, product = one_to_one
    state = core.reset(world, _task(world, product))
    craft = Action.make(ActionKind.CRAFT, product, count=2, inputs=[source], input_counts=[-1])
    new, result = jax.jit(core.step)(world, state, craft)
    assert Outcome(int(result.outcome)) == Outcome.BAD_COUNT
    assert int(new.counts[product]) == 0 and int(new.counts[source]) == 0


def test_core_step_refuses_a_craft_whose_product_would_overflow(world, one_to_one):
    source, product = one_to_one
    counts = jnp.zeros(world.n_items, jnp.int32).at[source].set(1).at[product].set(COUNT_MAX - 1)
    state = core.state_from_counts(world, _task(world, product), counts)
    craft = Action.make(ActionKind.CRAFT, product, count=2, inputs=[source], input_counts=[1])
    new, result = jax.jit(core.step)(world, state, craft)
    assert Outcome(int(result.outcome)) == Outcome.BAD_COUNT
    assert int(new.counts[product]) == COUNT_MAX - 1 and int(new.counts[source]) == 1
    room = state.replace(counts=state.counts.at[product].set(COUNT_MAX - 2))
    _, result = jax.jit(core.step)(world, room, craft)
    assert Outcome(int(result.outcome)) == Outcome.CRAFTED  # exactly fills to 2**31-1


def test_bad_counts_are_refused_in_a_vmapped_batch(world, one_to_one):
    source, product = one_to_one
    state = core.reset(world, _task(world, product))
    actions = jax.tree.map(lambda *xs: jnp.stack(xs), _get(source, 3), _get(source, -3))
    states = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    _, results = jax.jit(jax.vmap(core.step, in_axes=(None, 0, 0)))(world, states, actions)
    assert [Outcome(int(o)) for o in results.outcome] == [Outcome.GOT, Outcome.BAD_COUNT]


@pytest.mark.parametrize("kwargs, message", [
    (dict(count=2**31), "count 2147483648 does not fit int32"),
    (dict(inputs=[0], input_counts=[-(2**31) - 1]), "input_counts -2147483649 does not fit"),
])  # fmt: skip
def test_action_make_names_a_count_beyond_int32(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Action.make(ActionKind.GET, 0, **kwargs)


@pytest.mark.parametrize("command, problem", [
    ("craft 4 oak planks using 2147483648 oak logs",
     "bad count 2147483648 in command 'craft 4 oak planks using 2147483648 oak logs' "
     "(counts are 0..2147483647)"),
    ("craft 99999999999999999999 oak planks using 1 oak logs", "bad count 99999999999999999999"),
    ("craft 4 oak planks using -1 oak logs", "bad count -1 in command"),
    ("craft 4 oak planks using 2 oak logs", "unknown command 'craft 4 oak planks using 2 oak"),
])  # fmt: skip
def test_a_task_file_command_with_a_count_beyond_int32_is_a_bad_count(book, command, problem):
    line = json.dumps({"goal": "oak planks", "commands": [command]})
    loaded = parse_task_lines([GOOD_LINE.strip(), line], book, "tasks.jsonl")
    assert [r.line for r in loaded.records] == [1]  # the good line still loads
    assert loaded.errors == [f"tasks.jsonl:2: {problem}"] or loaded.errors[0].startswith(
        f"tasks.jsonl:2: {problem}"
    )


# ----------------------------------------------------------------------------------------
# TextCraftEnv.reset(seed=...) takes and refuses what the reference does
# ----------------------------------------------------------------------------------------

SEEDS = [0, 7, True, 2**31 - 1, 2**31, 2**63, 10**30, -1, -(2**40), 3.5, 3.0, "3", b"3",
         np.int64(7), np.uint32(1), [1]]  # fmt: skip


@pytest.mark.parametrize("seed", SEEDS, ids=repr)
def test_reset_seed_accepts_and_refuses_as_the_reference(seed):
    def outcome(env):
        try:
            env.reset(seed=seed)
        except Exception as error:  # noqa: BLE001 -- the exception is what is compared
            return type(error), str(error)
        return "ok", env.goal

    ours, theirs = outcome(TextCraftEnv()), outcome(reference_env())
    assert ours == theirs


def test_reset_with_a_seed_beyond_int32_gives_a_reproducible_task():
    env = TextCraftEnv()
    first, _ = env.reset(seed=2**31 + 5)
    again, _ = env.reset(seed=2**31 + 5)
    assert first == again
