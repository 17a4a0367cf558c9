"""Stored datasets and the training corpora: a save/load round trip replays in the true env
to every goal with the recorded validities, f_sg holds at every stored boundary (and the
boundaries are those of `subgoals.decompose`), the loader refuses what this code cannot
read, writes are atomic, and Φ / Φ0 match a hand-checked trajectory."""

import json
import os
import shutil
import types

import jax
import numpy as np
import pytest

from scope_jax.data import corpus as cp
from scope_jax.data import subgoals as sg
from scope_jax.data.build import (
    build_dataset,
    compute_subgoals,
    replay_states,
    subgoal_stats,
)
from scope_jax.data.demos import Demos, replay, task_instance_ids
from scope_jax.data.storage import FORMAT_VERSION, MANIFEST, load_dataset, save_dataset
from scope_jax.data.types import SPLITS, DatasetError, Split, SubgoalSet, check_decompositions
from scope_jax.env.types import ActionKind, Outcome
from scope_jax.presets import PRESETS

ALL = list(sg.DECOMPOSITIONS)


@pytest.fixture(scope="module")
def built():
    preset = PRESETS["smoke"].data
    return build_dataset(
        preset.demos, seed=3, n_train=48, n_valid=8, n_test=8, decompositions=ALL, preset="smoke"
    )


@pytest.fixture(scope="module")
def saved(built, tmp_path_factory):
    return save_dataset(built, str(tmp_path_factory.mktemp("data") / "smoke"))


@pytest.fixture(scope="module")
def loaded(saved):
    return load_dataset(saved)


def test_round_trip_keeps_every_array(built, loaded):
    assert loaded.manifest["sizes"] == {k: built[k].n for k in SPLITS}
    # The held-out splits hold the requested distinct instances, a trajectory each; other
    # copies of those instances are counted, not kept.
    sizes, stats = loaded.manifest["sizes"], loaded.manifest["stats"]
    assert sizes["valid"] == sizes["test"] == 8
    assert sum(sizes.values()) + stats["held_out_copies_dropped"] == 64
    for name in ("valid", "test"):
        assert len(set(task_instance_ids(built[name].demos).tolist())) == 8
    for name in SPLITS:
        for a, b in zip(
            jax.tree.leaves(built[name].demos), jax.tree.leaves(loaded[name].demos), strict=True
        ):
            np.testing.assert_array_equal(a, b)
        for dec in ALL:
            x, y = built[name].subgoals[dec], loaded[name].subgoals[dec]
            for field in ("n", "items", "counts", "boundaries"):
                np.testing.assert_array_equal(getattr(x, field), getattr(y, field))
    # Splits are by task instance: no instance in two splits.
    keys = {
        name: {
            (int(g), tuple(sorted(c.tolist())))
            for g, c in zip(loaded[name].demos.goal_index, loaded[name].demos.commands, strict=True)
        }
        for name in SPLITS
    }
    assert not (keys["train"] & keys["valid"] or keys["train"] & keys["test"])


def test_every_stored_trajectory_replays_to_its_goal(world, loaded):
    run = jax.jit(jax.vmap(lambda t, a: replay(world, t, a)[1]))
    for name in SPLITS:
        demos = loaded[name].demos
        results = jax.device_get(run(demos.tasks(world), demos.actions()))
        mask = np.asarray(demos.step_mask())
        np.testing.assert_array_equal(np.asarray(results.valid)[mask], demos.valid[mask])
        np.testing.assert_array_equal(np.asarray(results.outcome)[mask], demos.outcome[mask])
        terminated = np.asarray(results.terminated) & mask
        last = demos.length.astype(int) - 1
        assert terminated[np.arange(demos.n), last].all() and terminated.sum() == demos.n


def test_f_sg_holds_at_every_stored_boundary(world, loaded):
    split = loaded["train"]
    demos = split.demos
    states = np.asarray(replay_states(world, demos, np.arange(demos.n)))
    unreached = 0
    for dec in ALL:
        subgoals = split.subgoals[dec]
        check = sg.completion_fn(subgoals.completion)
        for s in range(demos.n):
            rows = subgoals.rows(s)
            dense = np.asarray(
                sg.dense_subgoals(subgoals.items[rows], subgoals.counts[rows], world.n_items)
            )
            bounds = subgoals.boundaries[rows]
            unreached += int((bounds < 0).sum())
            for k in np.flatnonzero(bounds >= 0):
                assert bool(check(states[s, bounds[k]], dense[k])), (dec, s, k)
            assert bounds[-1] == demos.length[s]  # the last subgoal is met at the end
    assert unreached > 0  # the llm totals are sometimes never held: the rule is exercised


def test_subgoals_and_boundaries_are_those_of_decompose(world, loaded):
    demos = loaded["train"].demos
    goals = np.asarray(world.goals)
    for s in range(12):
        trajectory = sg.Trajectory(
            goal=goals[demos.goal_index[s]],
            kind=demos.kind[s],
            item=demos.item[s],
            inputs=demos.inputs[s],
            input_counts=demos.input_counts[s],
            n_inputs=demos.n_inputs[s],
            valid=demos.valid[s],
            length=int(demos.length[s]),
            count=demos.count[s],
        )
        counts, _ = sg.replay_inventory(world, trajectory)
        trajectory = sg.Trajectory(**{**vars(trajectory), "counts": counts})
        for dec in ALL:
            ref = sg.decompose(dec, trajectory, world)
            stored = loaded["train"].subgoals[dec]
            rows = stored.rows(s)
            dense = sg.dense_subgoals(stored.items[rows], stored.counts[rows], world.n_items)
            np.testing.assert_array_equal(np.asarray(dense), ref.subgoals, err_msg=dec)
            np.testing.assert_array_equal(stored.boundaries[rows], ref.boundaries, err_msg=dec)


def _edited_copy(saved, tmp_path, **changes):
    path = tmp_path / "copy"
    shutil.copytree(saved, path)
    manifest = json.loads((path / MANIFEST).read_text())
    manifest.update(changes)
    (path / MANIFEST).write_text(json.dumps(manifest))
    return str(path)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"world_fingerprint": "0" * 16}, "world fingerprint 0000000000000000 differs"),
        ({"tokenizer_fingerprint": "f" * 16}, "tokenizer fingerprint ffffffffffffffff differs"),
        ({"format_version": 0}, r"format version 0 \(older\)"),
        ({"format_version": FORMAT_VERSION + 1}, r"\(newer\)"),
    ],
)
def test_loader_refuses_a_mismatch_by_name(saved, tmp_path, changes, message):
    with pytest.raises(DatasetError, match=message):
        load_dataset(_edited_copy(saved, tmp_path, **changes))


def test_loader_refuses_another_world_and_damage(book, saved, tmp_path):
    other = types.SimpleNamespace(commands=book.commands[:-1], items=book.items)
    with pytest.raises(DatasetError, match="world fingerprint .* differs .*commands or items"):
        load_dataset(saved, book=other)
    path = _edited_copy(saved, tmp_path)
    with open(os.path.join(path, "valid.npz"), "r+b") as fp:
        fp.seek(100)
        fp.write(b"\x00garbage")
    with pytest.raises(DatasetError, match="valid.npz does not match its sha256"):
        load_dataset(path)
    os.remove(os.path.join(path, MANIFEST))
    with pytest.raises(DatasetError, match="no manifest.json"):
        load_dataset(path)


def test_writes_are_atomic(built, saved, tmp_path, monkeypatch):
    real_savez, calls = np.savez, []

    def failing_savez(file, **arrays):
        calls.append(file)
        if len(calls) == 2:
            raise KeyboardInterrupt  # interrupted after the first split
        real_savez(file, **arrays)

    monkeypatch.setattr(np, "savez", failing_savez)
    target = tmp_path / "new"
    with pytest.raises(KeyboardInterrupt):
        save_dataset(built, str(target))
    assert os.listdir(tmp_path) == []  # nothing at the target, no partial folder left
    # An interrupted overwrite leaves the old dataset in place, loadable.
    shutil.copytree(saved, target)
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        save_dataset(built, str(target), overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["new"]
    assert load_dataset(str(target), splits=["test"])["test"].n == built["test"].n
    with pytest.raises(FileExistsError, match="overwrite"):
        save_dataset(built, str(target))
    # Overwriting replaces a dataset folder, never another one (a run's checkpoints).
    other = tmp_path / "run"
    (other / "employee").mkdir(parents=True)
    (other / "employee" / "result.json").write_text("{}")
    with pytest.raises(DatasetError, match="not a dataset folder"):
        save_dataset(built, str(other), overwrite=True)
    assert (other / "employee" / "result.json").read_text() == "{}"


# --------------------------------------------------------------------------- hand-checked
LOGS, PLANKS, SLAB = "minecraft:spruce_logs", "minecraft:spruce_planks", "minecraft:spruce_slab"
PLANKS_CMD = "craft 4 spruce planks using 1 spruce logs"
SLAB_CMD = "craft 6 spruce slab using 3 spruce planks"


@pytest.fixture(scope="module")
def tiny(book, world):
    """One spruce slab trajectory, T = 8 (4 steps):
    t0 get 1 spruce logs; t1 (injected) the slab command, invalid: no planks yet;
    t2 craft 4 spruce planks using 1 spruce logs; t3 craft 6 spruce slab using 3 planks."""
    item = book.items.index
    steps = [  # kind, item, count, inputs, input_counts, command, injected, valid, outcome
        (ActionKind.GET, item(LOGS), 1, [], [], -1, False, True, Outcome.GOT),
        (ActionKind.CRAFT, item(SLAB), 6, [item(PLANKS)], [3], book.command_index[SLAB_CMD],
         True, False, Outcome.MISSING_ITEMS),
        (ActionKind.CRAFT, item(PLANKS), 4, [item(LOGS)], [1], -1, False, True, Outcome.CRAFTED),
        (ActionKind.CRAFT, item(SLAB), 6, [item(PLANKS)], [3], -1, False, True, Outcome.CRAFTED),
    ]  # fmt: skip
    t_cap, k = 8, 5
    fields = {
        n: np.zeros((1, t_cap), np.int16)
        for n in ("kind", "item", "count", "n_inputs", "command", "outcome")
    }
    inputs, input_counts = np.zeros((1, t_cap, k), np.int16), np.zeros((1, t_cap, k), np.int8)
    injected, valid = np.zeros((1, t_cap), bool), np.zeros((1, t_cap), bool)
    for t, (kd, it, c, ins, cnts, cmd, inj, ok, out) in enumerate(steps):
        for name, value in (
            ("kind", kd),
            ("item", it),
            ("count", c),
            ("n_inputs", len(ins)),
            ("command", cmd),
            ("outcome", out),
        ):
            fields[name][0, t] = value
        inputs[0, t, : len(ins)], input_counts[0, t, : len(ins)] = ins, cnts
        injected[0, t], valid[0, t] = inj, ok
    commands = np.full((1, world.max_commands), -1, np.int16)
    commands[0, :2] = [book.command_index[SLAB_CMD], book.command_index[PLANKS_CMD]]
    goal_index = list(np.asarray(world.goals)).index(item(SLAB))
    demos = Demos(
        goal_index=np.array([goal_index], np.int16),
        commands=commands,
        n_commands=np.array([2], np.int16),
        length=np.array([4], np.int16),
        success=np.array([True]),
        inputs=inputs,
        input_counts=input_counts,
        injected=injected,
        valid=valid,
        **fields,
    )
    sets, ok = compute_subgoals(demos, world, ["llm", "hand", "remap-1.0"])
    assert ok.all()
    return Split(demos, sets)


def _texts(tokenizer, rows):
    return [tokenizer.decode(r) for r in rows]


def test_tiny_subgoals_by_hand(book, world, tiny):
    llm = tiny.subgoals["llm"]
    item = book.items.index
    assert llm.items[:, 0].tolist() == [item(LOGS), item(PLANKS), item(SLAB)]
    assert llm.counts[:, 0].tolist() == [1, 3, 1]
    assert llm.boundaries.tolist() == [1, 3, 4]  # s1 holds 1 log, s3 4 planks, s4 the slab
    hand = tiny.subgoals["hand"]
    assert hand.n.tolist() == [2] and hand.boundaries.tolist() == [3, 4]


def test_tiny_phi_by_hand(tokenizer, world, tiny):
    p = cp.phi(tiny, "llm", world=world, tokenizer=tokenizer)
    assert p["t"].tolist() == [0, 1, 2, 3]
    assert _texts(tokenizer, p["state_prev"]) == ["", "", "1 spruce logs", "1 spruce logs"]
    assert _texts(tokenizer, p["state"]) == [
        "",
        "1 spruce logs",
        "1 spruce logs",
        "4 spruce planks",
    ]
    assert _texts(tokenizer, p["action"]) == ["get 1 spruce logs", SLAB_CMD, PLANKS_CMD, SLAB_CMD]
    assert _texts(tokenizer, p["subgoal"]) == [
        "1 spruce logs",
        "3 spruce planks",
        "3 spruce planks",
        "1 spruce slab",
    ]
    assert p["subgoal_index"].tolist() == [0, 1, 1, 2]
    assert p["valid"].tolist() == [True, False, True, True]
    assert p["injected"].tolist() == [False, True, False, False]
    assert p["action"].shape == (4, cp.ACTION_LENGTH) and p["state"].shape == (4, 64)
    assert p["commands"].shape == (4, world.max_commands) and (p["commands"][:, 2:] == -1).all()
    assert (p["goal"] == np.asarray(world.goals)[tiny.demos.goal_index[0]]).all()
    only_valid = cp.phi(tiny, "llm", valid_only=True, world=world, tokenizer=tokenizer)
    assert only_valid["t"].tolist() == [0, 2, 3]
    counts = cp.phi(tiny, "llm", state_form="counts", world=world, tokenizer=tokenizer)
    assert counts["state"].shape == (4, world.n_items) and counts["state"][3].sum() == 4
    # Remapped: the agents see other names, completion keeps the true subgoal.
    remap = cp.phi(tiny, "remap-1.0", world=world, tokenizer=tokenizer)
    assert all(
        a != b
        for a, b in zip(
            _texts(tokenizer, remap["subgoal"]), _texts(tokenizer, p["subgoal"]), strict=True
        )
    )
    np.testing.assert_array_equal(remap["subgoal_items"], p["subgoal_items"])


def test_tiny_phi0_by_hand(tokenizer, world, tiny):
    p0 = cp.phi0(tiny, "llm", world=world, tokenizer=tokenizer)
    assert p0["start"].tolist() == [0, 1, 3] and p0["end"].tolist() == [1, 3, 4]
    assert _texts(tokenizer, p0["state_prev"]) == ["", "", "1 spruce logs"]
    assert _texts(tokenizer, p0["state"]) == ["", "1 spruce logs", "4 spruce planks"]
    assert _texts(tokenizer, p0["subgoal"]) == ["1 spruce logs", "3 spruce planks", "1 spruce slab"]
    assert _texts(tokenizer, p0["goal_tokens"]) == ["spruce slab"] * 3
    assert p0["last"].tolist() == [False, False, True]


def test_unreached_subgoals_are_dropped_and_merged_into_the_next(tokenizer, world, tiny):
    """With the planks subgoal never reached, steps 1-2 belong to the slab's subtrajectory."""
    llm = tiny.subgoals["llm"]
    changed = Split(tiny.demos, {"llm": SubgoalSet(
        "llm", "count", llm.n, llm.items, llm.counts, np.array([1, -1, 4], np.int16))})  # fmt: skip
    p = cp.phi(changed, "llm", world=world, tokenizer=tokenizer)
    assert p["subgoal_index"].tolist() == [0, 2, 2, 2]
    assert _texts(tokenizer, p["subgoal"])[1:] == ["1 spruce slab"] * 3
    p0 = cp.phi0(changed, "llm", world=world, tokenizer=tokenizer)
    assert p0["subgoal_index"].tolist() == [0, 2] and p0["start"].tolist() == [0, 1]
    assert subgoal_stats(changed.subgoals["llm"], tiny.demos)["unreached"] == 1
    # An empty subtrajectory (boundary equal to the previous one) is kept unless asked.
    empty = Split(tiny.demos, {"llm": SubgoalSet(
        "llm", "count", llm.n, llm.items, llm.counts, np.array([1, 1, 4], np.int16))})  # fmt: skip
    assert cp.phi0(empty, "llm", world=world, tokenizer=tokenizer)["start"].tolist() == [0, 1, 1]
    dropped = cp.phi0(empty, "llm", drop_empty=True, world=world, tokenizer=tokenizer)
    assert dropped["subgoal_index"].tolist() == [0, 2]


def test_phi_covers_every_step_and_phi0_every_reached_subgoal(world, tokenizer, loaded):
    split = loaded["train"]
    for dec in ("llm", "remap-0.5"):
        p = cp.phi(split, dec, world=world, tokenizer=tokenizer)
        assert len(p["t"]) == int(split.demos.length.astype(int).sum())
        p0 = cp.phi0(split, dec, world=world, tokenizer=tokenizer)
        assert len(p0["start"]) == int((split.subgoals[dec].boundaries >= 0).sum())
        assert (p0["end"] >= p0["start"]).all() and p0["last"].sum() == split.n


def test_text_corpus(book, world, tokenizer, loaded):
    split = loaded["train"]
    corpus = cp.text_corpus(split, world=world, tokenizer=tokenizer)
    tokens = corpus["tokens"]
    assert len(np.unique(tokens, axis=0)) == len(tokens) and tokens.any(1).all()
    rows = {r.tobytes() for r in tokens}
    for command in book.commands:  # every one of the world's commands
        ids = np.zeros(tokens.shape[1], np.int32)
        encoded = tokenizer.encode(command)
        ids[: len(encoded)] = encoded
        assert ids.tobytes() in rows, command
    p = cp.phi(split, "hand", world=world, tokenizer=tokenizer)
    for field in ("state", "action", "subgoal"):
        for r in p[field][p[field].any(1)]:
            padded = np.zeros(tokens.shape[1], np.int32)
            padded[: r.size] = r
            assert padded.tobytes() in rows, field
    assert abs(corpus["heldout"].mean() - 0.05) < 0.01
    again = cp.text_corpus(split, world=world, tokenizer=tokenizer)
    np.testing.assert_array_equal(again["heldout"], corpus["heldout"])
    assert set(np.unique(corpus["kind"]).tolist()) == set(range(len(cp.CORPUS_KINDS)))


def test_bad_names_are_refused(loaded):
    with pytest.raises(ValueError, match="unknown decomposition.*'nope'"):
        check_decompositions(["llm", "nope"])
    with pytest.raises(ValueError, match="not in this dataset"):
        cp.phi(Split(loaded["test"].demos, {}), "llm")
    with pytest.raises(ValueError, match="state_form"):
        cp.phi(loaded["test"], "llm", state_form="dense")
