"""`scope-jax data`: deterministic for a seed, different across seeds, clear errors, the
summary; and a smoke run of benchmarks/data_throughput.py (no timing is asserted)."""

import json
import os
import sys

import jax
import numpy as np
import pytest

from scope_jax.cli import main
from scope_jax.data.storage import MANIFEST, load_dataset
from scope_jax.data.types import SPLITS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = "--preset smoke --n 24 --n-valid 4 --n-test 4 --decompositions llm,hand".split()


def _run(tmp_path, name, seed, capsys):
    out = str(tmp_path / name)
    assert main(["data", *SMALL, "--out", out, "--seed", str(seed)]) == 0
    return load_dataset(out), capsys.readouterr().out


def _arrays(dataset):
    out = []
    for split in SPLITS:
        out += [np.asarray(x) for x in jax.tree.leaves(dataset[split].demos)]
        for s in dataset[split].subgoals.values():
            out += [s.n, s.items, s.counts, s.boundaries]
    return out


def test_deterministic_for_a_seed_and_different_across_seeds(tmp_path, capsys):
    a, summary = _run(tmp_path, "a", 5, capsys)
    b, _ = _run(tmp_path, "b", 5, capsys)
    c, _ = _run(tmp_path, "c", 6, capsys)
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a["train"].demos.goal_index, c["train"].demos.goal_index)
    for key in ("files", "sizes", "demo_config", "decompositions", "world_fingerprint"):
        assert a.manifest[key] == b.manifest[key], key
    assert a.manifest["seed"] == 5 and a.manifest["preset"] == "smoke"
    assert a.manifest["decompositions"] == ["llm", "hand"]
    dropped = a.manifest["stats"]["held_out_copies_dropped"]
    assert sum(a.manifest["sizes"].values()) + dropped == 32
    for words in (
        "trajectories: 32",
        "length: mean",
        "injected actions",
        "invalid",
        "discard rate",
        "subgoals per trajectory",
        "llm",
        "hand",
        "wall time",
        f"{dropped} other copies of those instances in no split",
    ):
        assert words in summary, words
    assert json.loads((tmp_path / "a" / MANIFEST).read_text())["stats"]["demos"]


def test_bad_arguments_get_clear_messages(tmp_path, capsys):
    out = str(tmp_path / "x")
    assert main(["data", "--preset", "smoke", "--out", out, "--decompositions", "llm,bogus"]) == 2
    assert "'bogus'" in capsys.readouterr().err and not os.path.exists(out)
    os.makedirs(out)
    assert main(["data", "--preset", "smoke", "--out", out]) == 2
    assert "--overwrite" in capsys.readouterr().err
    # --overwrite replaces a dataset, never a folder of something else or a file, and the
    # refusal comes before generation.
    (tmp_path / "x" / "notes.txt").write_text("keep me")
    assert main(["data", *SMALL, "--out", out, "--overwrite"]) == 2
    assert "not a dataset folder" in capsys.readouterr().err
    assert os.listdir(out) == ["notes.txt"]
    assert (tmp_path / "x" / "notes.txt").read_text() == "keep me"
    afile = tmp_path / "afile.txt"
    afile.write_text("a file")
    assert main(["data", *SMALL, "--out", str(afile), "--overwrite"]) == 2
    assert "is a file" in capsys.readouterr().err and afile.read_text() == "a file"
    assert main(["data", *SMALL, "--out", str(afile / "sub")]) == 2
    assert "is a file, so the folder cannot be made" in capsys.readouterr().err
    for argv, words in (
        (["--n", "0"], "--n: expected an integer >= 1"),
        (["--preset", "huge"], "invalid choice: 'huge'"),
        (["--seed", "-1"], "non-negative"),
    ):
        with pytest.raises(SystemExit):
            main(["data", "--out", out, *argv])
        assert words in capsys.readouterr().err, argv


def test_benchmark_quick_run_writes_the_results(tmp_path, capsys):
    sys.path.insert(0, ROOT)
    try:
        from benchmarks import data_throughput
    finally:
        sys.path.remove(ROOT)
    out = tmp_path / "data_throughput.json"
    returned = data_throughput.main(["--quick", "--output", str(out)])
    result = json.loads(out.read_text())
    assert result == json.loads(json.dumps(returned))
    for key in (
        "machine",
        "command",
        "date",
        "load_average_start",
        "wall_time_s",
        "ratio",
        "targets",
        "jax",
        "reference",
    ):
        assert key in result, key
    assert result["jax"]["trajectories"] > 0 and result["jax"]["trajectories_per_s"] > 0
    assert result["reference"]["trajectories"] == 3
    assert result["reference"]["solved"] == 3  # the reference env + planner reaches the goals
    assert "ratio JAX / reference" in capsys.readouterr().out
