"""The experiment scripts' own logic: tabulating finished runs, the ordering and monotonicity
checks the issue asks to be measured, and the figures, on hand-made run folders (no
training: the pipeline and the baseline rows have their own tests)."""

import dataclasses
import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "experiments"))

import archive_runs  # noqa: E402
import common  # noqa: E402
import compare_runs  # noqa: E402
import core_count_probe  # noqa: E402
import figures  # noqa: E402
import manager_rl  # noqa: E402
import ppo_flat  # noqa: E402
import readme_tables  # noqa: E402
import seeds  # noqa: E402
import subgoal_quality  # noqa: E402
import table1  # noqa: E402

from scope_jax.evaluation.reports import PLAN_BUCKET_NAMES  # noqa: E402
from scope_jax.pipeline.run import RESULTS_FILE  # noqa: E402


@pytest.fixture(autouse=True)
def no_cache_switch(monkeypatch):
    # The scripts point JAX's compilation cache at their root; the suite keeps its own.
    monkeypatch.setattr(common, "enable_compilation_cache", lambda root: None)


COMMIT = "c0ffee" * 6 + "abcd"  # the made-up commit of every hand-made run
CLEAN = {"commit": COMMIT, "dirty": False}
GAMES = 100  # per set: every rate below is a whole number of games


def _solved(rate, n=GAMES):
    """Per-game outcomes at `rate`, the solved games first (so two rows' sets are nested)."""
    k = round(rate * n)
    return "1" * k + "0" * (n - k)


def _sets(test, adapt, subgoal=0.5, **extra):
    return {name: {"success": rate, "subgoal_success": subgoal, "games": GAMES, **extra}
            for name, rate in (("test", test), ("adapt", adapt))}  # fmt: skip


def _game_rows(summary, set_name):
    """A run's `evaluation/<set>_games.jsonl` rows for a summary: ADaPT's rows name their
    game (id, goal), the test split's only their index, as the pipeline writes them."""
    rows = []
    reached = _solved(summary["subgoal_success"])
    for g, c in enumerate(_solved(summary["success"])):
        row = {"game": g, "success": c == "1", "subgoals": 4,
               "subgoals_reached": 4 if reached[g] == "1" else 0}  # fmt: skip
        if set_name == "adapt":
            row = {"id": f"env_{g}", "goal": f"item {g % 7}", "line": g + 1, **row}
        rows.append(row)
    return rows


def _write_run(root, seed, variant, sets, employee_subgoal=0.7, made_by=CLEAN, games=True):
    folder = common.run_folder(str(root), "smoke", seed, variant)
    os.makedirs(folder)
    stages = {
        "evaluation": {"sets": sets},
        "employee_cem": {"heldout_true_env_after": {"subgoal_success": employee_subgoal}},
    }
    record = {"stages": stages}
    if made_by is not None:  # runs older than provenance have none
        record["provenance"] = {**made_by, "packages": {}, "python": "3.11"}
    with open(os.path.join(folder, RESULTS_FILE), "w") as fp:
        json.dump(record, fp)
    if games:
        os.makedirs(os.path.join(folder, "evaluation"))
        for name, summary in sets.items():
            with open(common.games_file(folder, name), "w") as fp:
                fp.writelines(json.dumps(r) + "\n" for r in _game_rows(summary, name))
    return folder


# Made-up success rates, chosen so that each of the paper's claims is decided differently.
SEEDS = {  # seed: {row: (test, adapt)}
    0: {"llm": (0.40, 0.50), "hand": (0.38, 0.42), "flat": (0.36, 0.39),
        "no-manager-rl": (0.42, 0.40), "oracle": (1.0, 1.0), "random": (0.35, 0.2)},
    1: {"llm": (0.44, 0.52), "hand": (0.36, 0.46), "flat": (0.30, 0.41),
        "no-manager-rl": (0.40, 0.38), "oracle": (1.0, 1.0), "random": (0.33, 0.2)},
}  # fmt: skip


def _write_seed(root, seed, made_by=CLEAN, baseline_made_by=CLEAN, solved=True):
    rows = SEEDS[seed]
    for variant in table1.TRAINED:
        _write_run(root, seed, variant, _sets(*rows[variant]), made_by=made_by)
    baseline = {k: _sets(*rows[k]) for k in ("no-manager-rl", "oracle", "random")}
    for sets in baseline.values():
        for summary in sets.values():
            if solved:  # older baseline rows hold summaries only
                summary["solved"] = _solved(summary["success"])
    if baseline_made_by is not None:
        baseline["provenance"] = baseline_made_by
    with open(table1.baseline_file(str(root), "smoke", seed), "w") as fp:
        json.dump(baseline | {"seconds": 1.0}, fp)


def _argv(root, results, *seeds, extra=()):
    return ["--preset", "smoke", "--seeds", *map(str, seeds), "--no-train", "--root", str(root),
            "--results", str(results), "--quiet", *extra]  # fmt: skip


def _assert_made_by_this_code(data, md):
    from scope_jax.presets import get_preset, preset_dict
    from scope_jax.provenance import code_version

    assert data["code"] == code_version() and set(data["code"]) == {"commit", "dirty"}
    assert data["preset_full"] == json.loads(json.dumps(preset_dict(get_preset("smoke"))))
    assert data["started"] and data["wall_s"] >= 0
    assert md.rstrip("\n").split("\n")[-1] == common.commit_line(data["code"])
    assert str(code_version()["commit"]) in md.rstrip("\n").split("\n")[-1]


def test_a_result_file_leaves_the_code_clean_but_a_source_file_does_not(tmp_path, monkeypatch):
    """`code_version`'s dirty flag is about code: an untracked file in an output folder
    (what the previous script of a chain wrote) leaves a clean checkout clean; one beside
    the code makes it dirty. On a throw-away repository."""
    import shutil
    import subprocess

    from scope_jax import provenance

    if shutil.which("git") is None:
        pytest.skip("no git")
    (tmp_path / "experiments" / "results").mkdir(parents=True)
    (tmp_path / "code.py").write_text("x = 1\n")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(tmp_path)]
    for args in (["init", "-q"], ["add", "code.py"], ["commit", "-qm", "code"]):
        subprocess.run(git + args, check=True, capture_output=True)
    monkeypatch.setattr(provenance, "_REPO", str(tmp_path))
    version = provenance.code_version.__wrapped__
    assert version()["dirty"] is False
    (tmp_path / "experiments" / "results" / "table.json").write_text("{}")
    assert version()["dirty"] is False
    (tmp_path / "more.py").write_text("y = 2\n")
    assert version()["dirty"] is True


def test_a_result_says_how_many_cores_its_process_could_use(monkeypatch):
    """The same key gives other low bits on another number of usable cores, so a result's
    machine line names a pinned process's count beside the machine's; it records the
    package versions too."""
    from scope_jax import provenance

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert provenance.usable_cores() == 1 and provenance.cores_text() == "1 of 2 cores usable"
    assert provenance.provenance()["cores_usable"] == 1
    meta = common.provenance(["--x"], "now", 0.0)
    assert "1 of 2 cores usable, jax" in meta["machine"]
    # And the versions its numbers move with, the RL extra's among them.
    import jax

    assert meta["packages"]["jax"] == jax.__version__ and "rejax" in meta["packages"]
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert provenance.cores_text() == "2 cores"


def test_the_core_count_probe_calls_a_part_independent_only_when_every_count_agrees(
    tmp_path, monkeypatch, capsys
):
    by_cores = {1: {"forward": "aa", "gradient": "bb"}, 2: {"forward": "aa", "gradient": "cc"}}
    assert core_count_probe.compare(by_cores) == {"forward": True, "gradient": False}
    # Its table, from made-up hashes: one row a part, one column a flag set.
    monkeypatch.setattr(core_count_probe, "FLAG_SETS", ("", "--x=false"))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(core_count_probe, "run_pinned",
                        lambda n, flags: by_cores[n] if flags else by_cores[1])  # fmt: skip
    assert core_count_probe.main(["--results", str(tmp_path)]) == 0
    table = (tmp_path / "core_count_probe.md").read_text()
    assert "| gradient | same | differs |" in table and "| forward | same | same |" in table
    # One usable core has nothing to compare with: refused, saying why.
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert core_count_probe.main(["--results", str(tmp_path)]) == 2
    assert "it needs two to compare" in capsys.readouterr().err


def test_table1_tabulates_finished_seeds_and_checks_the_papers_ordering(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "results"
    for seed in SEEDS:
        _write_seed(root, seed)
    os.makedirs(common.run_folder(str(root), "smoke", 2, "llm"))  # seed 2: unfinished
    assert table1.main(_argv(root, results, 0, 1, 2)) == 0
    data = json.loads((results / "table1_smoke.json").read_text())
    assert data["seeds"] == [0, 1]
    llm = data["table"]["llm"]["test"]
    assert llm["n"] == 2 and llm["values"] == [0.40, 0.44] and llm["seeds"] == [0, 1]
    # The sample std (ddof=1): 0.02 * sqrt(2), not the population std's 0.02.
    assert llm["mean"] == pytest.approx(0.42) and llm["std"] == pytest.approx(0.02 * 2**0.5)
    assert data["table"]["oracle"]["adapt"]["mean"] == 1.0
    claims = {(c["higher"], c["lower"]): c for c in data["ordering"]["test"]}
    # hand >= llm: 0.37 vs 0.42 on the means; every game that differs favours llm
    hand = claims[("hand", "llm")]
    assert not hand["holds"] and hand["test"]["verdict"] == "contradicted"
    assert hand["test"]["difference"] == pytest.approx(-0.05)
    assert hand["test"]["interval_95"][1] < 0 and hand["test"]["p_one_sided"] == 1.0
    # llm > flat: +0.09 over 200 paired games
    flat = claims[("llm", "flat")]
    assert flat["holds"] and flat["test"]["verdict"] == "supported"
    assert flat["test"]["p_one_sided"] < 0.05 and flat["test"]["games"] == 2 * GAMES
    low, high = flat["test"]["interval_95"]
    assert 0 < low < 0.09 < high
    stated = {"test": "paired bootstrap over games", "resamples": 10_000, "seed": 0}
    assert {k: flat["test"][k] for k in stated} == stated
    # flat > no-manager-rl: 0.33 vs 0.41 fails (the baseline row's outcomes are its `solved`)
    nmrl = claims[("flat", "no-manager-rl")]
    assert not nmrl["holds"] and nmrl["difference"] == pytest.approx(-0.08)
    assert nmrl["test"]["verdict"] == "contradicted"
    # Deterministic: the same inputs give the same resamples.
    assert table1.main(_argv(root, results, 0, 1)) == 0
    again = json.loads((results / "table1_smoke.json").read_text())
    assert again["ordering"] == data["ordering"]
    table = (results / "table1_smoke.md").read_text()
    assert "| SCOPE (LLM subgoals) | 0.420 ± 0.028 (n=2) | 0.510 ± 0.014 (n=2) | 0.56 |" in table
    claim = "hand ≥ LLM: does not hold on the means (-0.050); bootstrap: -0.050, 95% interval"
    assert claim in table
    assert "Test: paired bootstrap over games" in table and "10,000 resamples" in table
    assert "numpy seed 0" in table
    # The runs it combined: one commit, clean.
    assert data["run_commits"] == [COMMIT] and not data["mixed_commits"]
    assert len(data["runs_made_by"]) == 8  # 3 runs and the baseline rows, per seed
    assert f"all made by commit `{COMMIT}` on a clean tree" in table
    _assert_made_by_this_code(data, table)
    # The per-game strings stay in the runs; the result file keeps the summaries.
    assert "solved" not in json.dumps(data["per_seed"])


def test_table1_with_one_seed_has_no_spread_and_with_none_writes_nothing(tmp_path, capsys):
    root, results = tmp_path / "runs", tmp_path / "results"
    argv = _argv(root, results, 0)
    assert table1.main(argv) == 1
    assert "nothing to tabulate" in capsys.readouterr().err
    assert not results.exists()
    _write_seed(root, 0)
    assert table1.main(argv) == 0
    data = json.loads((results / "table1_smoke.json").read_text())
    assert {e["std"] for row in data["table"].values() for e in row.values()} == {None}
    table = (results / "table1_smoke.md").read_text()
    assert "| SCOPE (LLM subgoals) | 0.400 (n=1) | 0.500 (n=1) | 0.56 |" in table
    # One seed still has its games: the claims are tested on them.
    assert {c["test"]["games"] for c in data["ordering"]["adapt"]} == {GAMES}


def test_table1_refuses_runs_of_other_commits_dirty_trees_or_unknown_commits(tmp_path, capsys):
    results = tmp_path / "results"
    cases = {  # name: (seed 0's runs, seed 1's runs, seed 1's baseline rows)
        "mixed": (CLEAN, {"commit": "beef" * 10, "dirty": False}, CLEAN),
        "dirty": (CLEAN, {"commit": COMMIT, "dirty": True}, CLEAN),
        "unknown": (CLEAN, CLEAN, None),  # baseline rows from before provenance
    }  # fmt: skip
    for name, (first, second, baseline) in cases.items():
        root = tmp_path / name
        _write_seed(root, 0, first)
        _write_seed(root, 1, second, baseline)
        assert table1.main(_argv(root, results, 0, 1)) == 2, name
        err = capsys.readouterr().err
        assert "refusing to combine" in err and "--allow-mixed-commits" in err
        # Every run is named with its commit and tree state.
        for seed in (0, 1):
            for variant in table1.TRAINED:
                assert common.run_folder(str(root), "smoke", seed, variant) + ": " in err
        assert f"{table1.baseline_file(str(root), 'smoke', 1)}: " in err
        assert {"mixed": "beef" * 10 + " (clean tree)", "dirty": f"{COMMIT} (dirty tree)",
                "unknown": "baseline_rows.json: unknown commit"}[name] in err  # fmt: skip
        assert not results.exists()
    # Told to, it combines them, and says so.
    root = tmp_path / "mixed"
    assert table1.main(_argv(root, results, 0, 1, extra=["--allow-mixed-commits"])) == 0
    data = json.loads((results / "table1_smoke.json").read_text())
    assert data["run_commits"] == sorted([COMMIT, "beef" * 10])
    assert data["mixed_commits"] and data["allow_mixed_commits"]
    folder = common.run_folder(str(root), "smoke", 1, "llm")
    assert data["runs_made_by"][folder] == {"commit": "beef" * 10, "dirty": False}
    assert "Runs: **mixed** (--allow-mixed-commits)" in (results / "table1_smoke.md").read_text()
    # Runs with no provenance at all count as an unknown commit.
    root = tmp_path / "old"
    _write_seed(root, 0, None, None)
    assert table1.main(_argv(root, results, 0)) == 2
    assert "llm: unknown commit" in capsys.readouterr().err
    assert table1.main(_argv(root, results, 0, extra=["--allow-mixed-commits"])) == 0
    old = json.loads((results / "table1_smoke.json").read_text())
    assert old["run_commits"] == [common.UNKNOWN_COMMIT]


def test_table1_claims_on_rows_without_per_game_outcomes_are_not_tested(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "results"
    _write_seed(root, 0, solved=False)  # baseline rows made before they kept `solved`
    assert table1.main(_argv(root, results, 0)) == 0
    data = json.loads((results / "table1_smoke.json").read_text())
    claims = {(c["higher"], c["lower"]): c for c in data["ordering"]["test"]}
    assert claims[("llm", "flat")]["test"]["verdict"] == "supported"
    untested = claims[("flat", "no-manager-rl")]
    assert untested["test"] is None
    assert untested["untested"] == "no per-game outcomes: not tested (no-manager-rl (seed 0))"
    table = (results / "table1_smoke.md").read_text()
    assert ("non-hierarchical > without manager RL: does not hold on the means (-0.060); "
            "bootstrap: no per-game outcomes: not tested") in table  # fmt: skip


def test_table1_refuses_to_pair_rows_measured_on_other_games(tmp_path, capsys):
    root, results = tmp_path / "runs", tmp_path / "results"
    _write_seed(root, 0)
    path = common.games_file(common.run_folder(str(root), "smoke", 0, "hand"), "adapt")
    rows = [json.loads(line) for line in open(path)]
    rows[3]["goal"] = "another item"
    with open(path, "w") as fp:
        fp.writelines(json.dumps(r) + "\n" for r in rows)
    assert table1.main(_argv(root, results, 0)) == 2
    err = capsys.readouterr().err
    assert "not the same games: game 3 is {'goal': 'another item'}" in err and path in err
    # A run with fewer games than the other cannot be paired either.
    with open(path, "w") as fp:
        fp.writelines(json.dumps(r) + "\n" for r in rows[:50])
    assert table1.main(_argv(root, results, 0)) == 2
    assert f"{path} has 50 games" in capsys.readouterr().err
    assert not results.exists()


def _split(*successes, games=(10, 20, 30, 0)):
    return {b: {"games": n, "success": None if n == 0 else s}
            for b, s, n in zip(PLAN_BUCKET_NAMES, successes, games, strict=True)}  # fmt: skip


def test_table1_splits_each_row_by_plan_length_beside_the_random_agent(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "results"
    for seed in SEEDS:
        _write_seed(root, seed)
    for seed, scale in ((0, 1.0), (1, 0.5)):  # the llm run's split, and its random agent's
        path = os.path.join(common.run_folder(str(root), "smoke", seed, "llm"), RESULTS_FILE)
        record = json.loads(open(path).read())
        for summary in record["stages"]["evaluation"]["sets"].values():
            summary["report"] = {"success_by_plan_length": _split(0.8 * scale, 0.6, 0.4, 0.0)}
            summary["random_agent"] = {"success_by_plan_length": _split(0.5, 0.1 * scale, 0, 0)}
        open(path, "w").write(json.dumps(record))
    # A baseline row with its own split: the random row's split is set beside it.
    path = table1.baseline_file(str(root), "smoke", 0)
    baseline = json.loads(open(path).read())
    baseline["no-manager-rl"]["test"]["success_by_plan_length"] = _split(0.9, 0.7, 0.5, 0)
    baseline["random"]["test"]["success_by_plan_length"] = _split(0.4, 0.2, 0.0, 0)
    open(path, "w").write(json.dumps(baseline))
    assert table1.main(_argv(root, results, 0, 1)) == 0
    data = json.loads((results / "table1_smoke.json").read_text())
    llm = data["by_plan_length"]["llm"]["test"]
    assert llm["3-4"]["games"] == 20 and llm["17+"]["games"] == 0
    assert llm["3-4"]["success"]["mean"] == pytest.approx(0.6)  # (0.8 + 0.4) / 2
    assert llm["3-4"]["success"]["n"] == 2 and llm["17+"]["success"] is None
    assert llm["5-8"]["random"]["mean"] == pytest.approx(0.075)
    nmrl = data["by_plan_length"]["no-manager-rl"]["test"]
    assert nmrl["3-4"]["success"]["n"] == 1 and nmrl["3-4"]["random"]["mean"] == 0.4
    assert "random" not in data["by_plan_length"]  # it is beside every row
    assert "hand" not in data["by_plan_length"]  # no split recorded
    table = (results / "table1_smoke.md").read_text()
    assert ("Success by the planner's plan length, test (mean over the seeds; ours / the "
            "random agent at the same budget on the same games)") in table  # fmt: skip
    assert "| setting | 3-4 steps | 5-8 steps | 9-16 steps | 17+ steps |" in table
    assert "| games (summed over the seeds) | 20 | 40 | 60 | 0 |" in table
    row = "| SCOPE (LLM subgoals) | 0.600 / 0.500 | 0.600 / 0.075 | 0.400 / 0.000 | - / - |"
    assert row in table
    # Its split is recorded on one seed of the two: the row says so.
    row = "| SCOPE without manager RL (fixed hand-engineered sequences) (n=1) | 0.900 / 0.400 |"
    assert row in table


def test_paired_bootstrap_resamples_games_with_replacement_pairs_rows_and_pools_seeds():
    def games(solved, **kw):
        return common.solved_games(solved, "made up") if not kw else common.Games(**kw)

    # One game differs, a solves it: the difference is <= 0 exactly when no resample of the
    # 10 games draws it, P = 0.9 ** 10 (draws with replacement, as many as there are games).
    one = common.paired_bootstrap([(games("1" + "0" * 9), games("0" * 10))])
    assert one["p_one_sided"] == pytest.approx(0.9**10, abs=0.02)
    assert one["difference"] == pytest.approx(0.1) and one["games"] == 10
    # Two seeds, that game in each: both seeds are resampled, and pooled: P = 0.9 ** 20.
    pair = (games("1" + "0" * 9), games("0" * 10))
    two = common.paired_bootstrap([pair, pair])
    assert two["p_one_sided"] == pytest.approx(0.9**20, abs=0.02)
    # A seed where the rows agree adds games but no difference: P stays 0.9 ** 10.
    agree = common.paired_bootstrap([pair, (games("01" * 5), games("01" * 5))])
    assert agree["p_one_sided"] == pytest.approx(0.9**10, abs=0.02)
    assert agree["difference"] == pytest.approx(0.05) and agree["games"] == 20
    # The same indices for both rows: equal rows never differ, whatever is drawn.
    same = common.paired_bootstrap([(games("0110100111"), games("0110100111"))])
    assert same["interval_95"] == [0.0, 0.0] and same["p_one_sided"] == 1.0
    assert same["verdict"] == "not resolved"
    # Deterministic (a fixed numpy seed), and another seed is another draw.
    assert common.paired_bootstrap([pair]) == one
    assert common.paired_bootstrap([pair], seed=1)["p_one_sided"] != one["p_one_sided"]
    # Subgoal success: reached over made, pooled over the games.
    a = games(None, source="a", success=np.zeros(4, bool), subgoals=np.array([2, 2, 4, 4]),
              reached=np.array([2, 2, 4, 0]), identity=())  # fmt: skip
    b = games(None, source="b", success=np.zeros(4, bool), subgoals=np.array([2, 2, 4, 4]),
              reached=np.array([0, 0, 4, 0]), identity=())  # fmt: skip
    sub = common.paired_bootstrap([(a, b)], "subgoal_success")
    assert sub["difference"] == pytest.approx(8 / 12 - 4 / 12)
    # A row without subgoal counts (a '0'/'1' string) cannot be tested on them.
    assert common.paired_bootstrap([(games("0101"), games("0101"))], "subgoal_success") is None


def test_paired_bootstrap_refuses_outcomes_of_other_games():
    def named(source, goal):
        return common.Games(source, np.ones(3, bool),
                            identity=({"game": 0, "goal": "x"}, {"game": 1, "goal": goal},
                                      {"game": 2}))  # fmt: skip

    a, b = named("a", "y"), named("b", "z")
    with pytest.raises(common.RefusedError, match="game 1 is {'goal': 'y'} in a but"):
        common.paired_bootstrap([(a, b)])
    # Fields only one side has are not compared (a '0'/'1' string knows only the index).
    common.paired_bootstrap([(a, common.solved_games("111", "c"))])
    with pytest.raises(common.RefusedError, match="c has 2"):
        common.paired_bootstrap([(a, common.solved_games("11", "c"))])
    assert common.solved_games(None, "x") is None and common.solved_games("012", "x") is None


def test_write_results_records_what_made_the_file(tmp_path):
    with pytest.raises(ValueError, match="must record code, started, wall_s, preset_full"):
        common.write_results("x", {"table": 1}, "# x", str(tmp_path))
    meta = common.provenance([], common.now(), 0.0, "smoke")
    common.write_results("x", {"table": 1, **meta}, "# x\n\n| a |\n", str(tmp_path))
    _assert_made_by_this_code(json.loads((tmp_path / "x.json").read_text()),
                              (tmp_path / "x.md").read_text())  # fmt: skip
    assert common.provenance([], common.now(), 0.0)["preset_full"] is None
    assert common.commit_label({"commit": None, "dirty": None}) == common.UNKNOWN_COMMIT
    assert common.commit_label({"commit": "abc", "dirty": None}) == "abc (tree state unknown)"


def _quality_table(means):
    return {v: {"success": {"mean": m[0], "std": 0.0, "n": 1},
                "subgoal_success": {"mean": m[1], "std": 0.0, "n": 1}}
            for v, m in means.items()}  # fmt: skip


def test_monotone_checks_every_step_of_the_remap_sweep():
    down = _quality_table({"llm": (0.5, 0.8), "remap-0.25": (0.3, 0.6), "remap-0.5": (0.3, 0.4),
                           "remap-1.0": (0.1, 0.2)})  # fmt: skip
    check = subgoal_quality.monotone(down)
    assert check["success"]["holds"] and check["success"]["complete"]
    assert [s["change"] for s in check["subgoal_success"]["steps"]] == pytest.approx([-0.2] * 3)
    up = _quality_table({"llm": (0.5, 0.8), "remap-0.5": (0.52, 0.4), "remap-1.0": (0.1, 0.2)})
    check = subgoal_quality.monotone(up)
    assert check["success"]["holds"] is False and not check["success"]["complete"]
    assert check["subgoal_success"]["holds"] is True
    assert subgoal_quality.monotone(_quality_table({"llm": (0.5, 0.8)}))["success"]["holds"] is None


def test_subgoal_quality_tabulates_runs_and_fig6_draws_them(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "results"
    means = {"llm": (0.40, 0.60), "noqty": (0.30, 0.50), "remap-0.25": (0.20, 0.40),
             "remap-1.0": (0.25, 0.10)}  # fmt: skip
    for variant, (success, subgoal) in means.items():
        _write_run(root, 0, variant, _sets(success, success, subgoal), employee_subgoal=0.9)
    argv = ["--preset", "smoke", "--seeds", "0", "--no-train", "--root", str(root),
            "--results", str(results), "--quiet"]  # fmt: skip
    assert subgoal_quality.main(argv) == 0
    data = json.loads((results / "subgoal_quality_smoke.json").read_text())
    assert set(data["table"]) == set(means)
    assert data["table"]["noqty"]["subgoal_success"]["mean"] == pytest.approx(0.5)
    assert data["table"]["llm"]["employee_subgoal_success_heldout"] == pytest.approx(0.9)
    # ultimate success rises from p = 0.25 to 1.0, so it is not monotone; p = 0.5 is missing
    assert data["monotone"]["success"]["holds"] is False
    assert data["monotone"]["subgoal_success"]["holds"] is True
    assert not data["monotone"]["success"]["complete"]
    table = (results / "subgoal_quality_smoke.md").read_text()
    assert "| remapped p = 0.5 | not run |" in table
    assert "- success: no (not every p measured)" in table
    # One seed: no std.
    assert data["table"]["llm"]["success"]["std"] is None and "0.400 (n=1)" in table
    # Each step of the sweep by the paired bootstrap over the test split's games.
    success = data["monotone"]["success"]["steps"]
    assert [(s["from"], s["to"]) for s in success] == [(0.0, 0.25), (0.25, 1.0)]
    assert [s["test"]["verdict"] for s in success] == ["supported", "contradicted"]
    assert success[0]["test"]["difference"] == pytest.approx(0.20)  # p=0 minus p=0.25
    subgoal = data["monotone"]["subgoal_success"]["steps"]
    assert [s["test"]["verdict"] for s in subgoal] == ["supported", "supported"]
    assert subgoal[1]["test"]["difference"] == pytest.approx(0.30)  # reached over made
    assert subgoal[1]["test"]["figure"] == "subgoal_success"
    assert ("  - p=0.25 → 1: +0.050 on the means; bootstrap that it falls (p=0.25 minus "
            "p=1): -0.050, 95% interval") in table  # fmt: skip
    assert "Test: paired bootstrap over games" in table
    # The paper's no-quantity claim, llm against noqty by the same paired bootstrap.
    noqty = data["no_quantities"]
    assert noqty["success"]["change"] == pytest.approx(-0.10) and noqty["success"]["lower"]
    assert noqty["success"]["test"]["difference"] == pytest.approx(0.10)  # llm minus noqty
    assert noqty["subgoal_success"]["test"]["figure"] == "subgoal_success"
    assert ("- success: llm 0.400, noqty 0.300: -0.100 on the means; bootstrap that it falls "
            "(llm minus noqty): +0.100, 95% interval") in table  # fmt: skip
    # Its subgoal figures are of another kind of subgoal, and the table says so.
    assert "do not compare with the other rows'" in table
    assert [line.endswith("not the paper's claim") for line in table.splitlines()
            if line.startswith("- subgoal success: llm")] == [True]  # fmt: skip
    assert data["run_commits"] == [COMMIT] and len(data["runs_made_by"]) == 4
    _assert_made_by_this_code(data, table)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = figures.fig6("smoke", plt, str(results))
    assert path == str(results / "fig6_subgoal_quality_smoke.png")
    image = plt.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and np.ptp(image) > 0


def test_subgoal_quality_refuses_runs_of_other_commits_and_untested_steps_say_so(tmp_path,
                                                                               capsys):  # fmt: skip
    root, results = tmp_path / "runs", tmp_path / "results"
    _write_run(root, 0, "llm", _sets(0.4, 0.4, 0.6))
    _write_run(root, 0, "remap-0.25", _sets(0.3, 0.3, 0.5), games=False)  # no per-game file
    _write_run(root, 0, "remap-1.0", _sets(0.2, 0.2, 0.4), made_by=None)  # an older run
    argv = _argv(root, results, 0)
    assert subgoal_quality.main(argv) == 2
    err = capsys.readouterr().err
    assert f"{common.run_folder(str(root), 'smoke', 0, 'remap-1.0')}: unknown commit" in err
    assert f"{common.run_folder(str(root), 'smoke', 0, 'llm')}: {COMMIT} (clean tree)" in err
    assert not results.exists()
    assert subgoal_quality.main([*argv, "--allow-mixed-commits"]) == 0
    data = json.loads((results / "subgoal_quality_smoke.json").read_text())
    assert data["run_commits"] == sorted([COMMIT, common.UNKNOWN_COMMIT])
    steps = data["monotone"]["success"]["steps"]
    assert all(s["test"] is None for s in steps)
    assert steps[0]["untested"] == ("no per-game outcomes: not tested "
                                    "(remap-0.25 (seed 0))")  # fmt: skip
    assert "bootstrap that it falls (p=0 minus p=0.25): no per-game outcomes: not tested" in (
        results / "subgoal_quality_smoke.md").read_text()  # fmt: skip
    assert data["no_quantities"] is None  # no noqty run
    assert "- not measured (the llm and noqty rows are both needed)" in (
        results / "subgoal_quality_smoke.md").read_text()  # fmt: skip


def test_fig4_draws_each_variant_over_its_seeds_and_nothing_without_runs(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root, results = tmp_path / "runs", tmp_path / "results"
    assert figures.fig4(str(root), "smoke", [0, 1], ["llm"], plt, str(results)) is None
    for seed in (0, 1):
        stage = os.path.join(common.run_folder(str(root), "smoke", seed, "llm"), "manager_cem")
        os.makedirs(stage)
        with open(os.path.join(stage, "metrics.jsonl"), "w") as fp:
            for it in range(1, 4):
                fp.write(json.dumps({"iteration": it, "success": 0.1 * it + 0.05 * seed}) + "\n")
        metrics = {"heldout_true_env_before": {"success": 0.3},
                   "heldout_true_env_after": {"success": 0.35 + 0.1 * seed}}  # fmt: skip
        with open(os.path.join(stage, "result.json"), "w") as fp:
            json.dump({"metrics": metrics}, fp)
    drawn, real = {}, figures.mean_std
    monkeypatch.setattr(figures, "mean_std", lambda g: drawn.setdefault("llm", real(g)))
    path = figures.fig4(str(root), "smoke", [0, 1], ["llm", "hand"], plt, str(results))
    # before: 0.3 on both seeds; after: 0.35 and 0.45 (mean 0.40, sample std 0.05 * sqrt(2));
    # hand has no run
    mean, std = drawn["llm"]
    assert mean == pytest.approx([0.3, 0.4]) and std == pytest.approx([0.0, 0.05 * 2**0.5])
    # One seed: no std, and the figure is still drawn (without error bars).
    monkeypatch.setattr(figures, "mean_std", real)
    assert figures.mean_std([[0.3], [0.5, 0.7]])[1] == [None, pytest.approx(0.1 * 2**0.5)]
    assert figures.fig4(str(root), "smoke", [1], ["llm"], plt, str(results)) is not None
    assert path == str(results / "fig4_manager_rl_smoke.png")
    assert np.ptp(plt.imread(path)) > 0
    # A run with cached checkpoint points: drawn as its own dotted line; without the cache
    # and without `checkpoints`, nothing is computed (these made-up runs could not be).
    folder = common.run_folder(str(root), "smoke", 0, "llm")
    assert figures.manager_checkpoint_points(folder, compute=False) is None
    cached = [{"iteration": 0, "success": 0.3}, {"iteration": 2, "success": 0.5},
              {"iteration": 3, "success": 0.35}]  # fmt: skip
    with open(os.path.join(folder, figures.FIG4_FILE), "w") as fp:
        json.dump(cached, fp)
    axes = []
    subplots = plt.subplots
    monkeypatch.setattr(plt, "subplots", lambda **kw: axes.append(subplots(**kw)) or axes[-1])
    assert figures.fig4(str(root), "smoke", [0, 1], ["llm"], plt, str(results)) is not None
    dotted = [line for line in axes[0][1].get_lines() if line.get_linestyle() == ":"]
    assert len(dotted) == 1  # seed 1 has no cached points
    assert list(dotted[0].get_xdata()) == [0, 2, 3]
    assert list(dotted[0].get_ydata()) == [0.3, 0.5, 0.35]


def test_table1_reads_the_ppo_rows_of_ppo_flat_and_checks_their_commit(tmp_path, capsys):
    root, results = tmp_path / "runs", tmp_path / "results"
    _write_seed(root, 0)
    os.makedirs(results)
    variants = {v: {"per_seed": {"0": _sets(t, a)}} for v, (t, a) in
                (("plain", (0.01, 0.02)), ("masked", (0.11, 0.12)))}  # fmt: skip
    variants["masked"]["per_seed_sampled"] = {"0": _sets(0.61, 0.62)}
    ppo = results / "ppo_flat_smoke.json"
    own = {"kind": "pipeline", "seed": 0, "data": str(root / "smoke" / "seed0" / "llm" / "data")}
    ppo.write_text(json.dumps({"variants": variants, "code": CLEAN, "test_source": {"0": own}}))
    assert table1.main(_argv(root, results, 0)) == 0
    table = (results / "table1_smoke.md").read_text()
    assert "| flat PPO (rejax), no action mask, greedy | 0.010 (n=1) | 0.020 (n=1) | - |" in table
    masked = "| flat PPO (rejax), with the action mask, greedy | 0.110 (n=1) | 0.120 (n=1) | - |"
    assert masked in table
    sampled = "| flat PPO (rejax), with the action mask, sampled actions | 0.610 (n=1) | 0.620"
    assert sampled in table
    # Scored on another seed's split, or another root's: the test cell is not comparable.
    for other in ({**own, "seed": 1}, {**own, "data": str(tmp_path / "elsewhere")}):
        ppo.write_text(json.dumps({"variants": variants, "code": CLEAN,
                                   "test_source": {"0": other}}))  # fmt: skip
        assert table1.main(_argv(root, results, 0)) == 0
        table = (results / "table1_smoke.md").read_text()
        assert "| flat PPO (rejax), no action mask, greedy | - | 0.020 (n=1) | - |" in table
        assert "did not score seed 0 on this table's test split" in capsys.readouterr().err
    # A file from before `code` was recorded: its `git` record, here another commit.
    ppo.write_text(json.dumps({"variants": variants, "git": {"commit": "beef", "dirty": False}}))
    assert table1.main(_argv(root, results, 0)) == 2
    assert f"{ppo}: beef (clean tree)" in capsys.readouterr().err


def test_table1_tests_scope_against_the_sampled_ppo_row_on_the_same_games(tmp_path, capsys):
    """The PPO rows' per-game outcomes (`ppo_flat.py`'s `solved`) enter a paired bootstrap
    against SCOPE's, the games checked by the identity the file records; an ADaPT game
    whose line differs is refused by name, and a file without outcomes leaves the claim
    untested (and says so)."""
    root, results = tmp_path / "runs", tmp_path / "results"
    _write_seed(root, 0)
    os.makedirs(results)
    sampled = _sets(0.61, 0.62)
    for summary in sampled.values():
        summary["solved"] = _solved(summary["success"])
    variants = {
        "masked": {"per_seed": {"0": _sets(0.11, 0.12)}, "per_seed_sampled": {"0": sampled}}
    }
    own = {"kind": "pipeline", "seed": 0, "data": str(root / "smoke" / "seed0" / "llm" / "data")}
    identity = {
        "test": [{"goal": f"item {g}"} for g in range(GAMES)],
        "adapt": [{"line": g + 1} for g in range(GAMES)],
    }  # as _game_rows' lines
    ppo = results / "ppo_flat_smoke.json"

    def write(identity, variants=variants):
        ppo.write_text(json.dumps({"variants": variants, "code": CLEAN, "test_source": {"0": own},
                                   "game_identity": {"0": identity}}))  # fmt: skip

    write(identity)
    assert table1.main(_argv(root, results, 0)) == 0
    table = (results / "table1_smoke.md").read_text()
    data = json.loads((results / "table1_smoke.json").read_text())
    beyond = table.split("Beyond the paper")[1]
    # SCOPE's 40 solved test games are among PPO's 61 (nested): no resample puts SCOPE
    # ahead, so the claim is contradicted, not merely unmet.
    line = next(x for x in beyond.split("\n") if x.startswith("  - LLM > flat PPO"))
    assert line.startswith("  - LLM > flat PPO (masked, sampled): does not hold on the means "
                           "(-0.210); bootstrap: -0.210, 95% interval [")  # fmt: skip
    assert line.endswith("p = 1.0000: contradicted")
    claim = data["ordering_beyond_paper"]["adapt"][0]
    assert (claim["higher"], claim["lower"]) == ("llm", "ppo-masked-sampled")
    assert claim["test"]["difference"] == pytest.approx(0.50 - 0.62)
    assert "solved" not in json.dumps(data["per_seed"])  # the strings stay in the PPO file
    # One ADaPT game's line differs from the run's: not the same games, refused by name.
    shifted = {**identity, "adapt": [{"line": g + 2} for g in range(GAMES)]}
    write(shifted)
    assert table1.main(_argv(root, results, 0)) == 2
    err = capsys.readouterr().err
    assert "not the same games: game 0 is {'line': 1}" in err and "ppo-masked-sampled" in err
    # A file from before the outcomes were kept: the claim is listed, untested.
    for summary in sampled.values():
        del summary["solved"]
    write(identity)
    assert table1.main(_argv(root, results, 0)) == 0
    beyond = (results / "table1_smoke.md").read_text().split("Beyond the paper")[1]
    assert "no per-game outcomes: not tested (ppo-masked-sampled (seed 0))" in beyond


def test_an_archive_of_the_runs_tabulates_as_the_runs_do_and_keeps_only_small_files(
    tmp_path, capsys
):
    """`archive_runs.py` copies what the tables read (and nothing of datasets, checkpoints,
    links or big files); Table 1 from the archive equals Table 1 from the runs, with the PPO
    rows' test cell kept through the archive's record of where each run was made."""
    root, results, to = tmp_path / "runs", tmp_path / "results", tmp_path / "archive"
    for seed in SEEDS:
        _write_seed(root, seed)
    llm = common.run_folder(str(root), "smoke", 0, "llm")
    for part in ("data", os.path.join("employee", "checkpoints")):
        os.makedirs(os.path.join(llm, part))
    for name in (os.path.join("data", "manifest.json"), os.path.join("employee", "checkpoints",
                 "meta.json"), os.path.join("latents", "latents.npz")):  # fmt: skip
        os.makedirs(os.path.dirname(os.path.join(llm, name)), exist_ok=True)
        with open(os.path.join(llm, name), "w") as fp:
            fp.write("{}")
    with open(os.path.join(llm, "employee", "metrics.jsonl"), "w") as fp:
        fp.write('{"step": 1}\n')
    with open(os.path.join(llm, "big.json"), "w") as fp:
        fp.write("x" * 200_000)
    hand = common.run_folder(str(root), "smoke", 0, "hand")
    os.symlink(os.path.join(llm, "employee"), os.path.join(hand, "employee"))
    points = [{"iteration": 0, "subgoal_success": 0.5, "success": 0.4}]
    with open(os.path.join(llm, figures.FIG5_FILE), "w") as fp:  # Fig. 5's cache, seed 0 llm
        json.dump(points, fp)
    os.makedirs(common.run_folder(str(root), "smoke", 1, "remap-0.5"))  # unfinished
    own = {str(k): {"kind": "pipeline", "seed": k,
                    "data": os.path.join(common.run_folder(str(root), "smoke", k, "llm"), "data")}
           for k in SEEDS}  # fmt: skip
    variants = {v: {"per_seed": {str(k): _sets(0.01, 0.02) for k in SEEDS}}
                for v in ("plain", "masked")}  # fmt: skip
    os.makedirs(results)
    (results / "ppo_flat_smoke.json").write_text(
        json.dumps({"variants": variants, "code": CLEAN, "test_source": own})
    )
    argv = ["--root", str(root), "--preset", "smoke", "--seeds", "0", "1", "--to", str(to),
            "--max-mb", "0.1"]  # fmt: skip
    assert archive_runs.main(argv) == 0
    out = capsys.readouterr().out
    assert "not archived (unfinished): seed 1: remap-0.5" in out
    assert f"no {figures.FIG4_FILE} in {os.path.join('smoke', 'seed0', 'llm')}" in out
    assert f"no {figures.FIG5_FILE} in {os.path.join('smoke', 'seed0', 'llm')}" not in out
    assert f"left out (over 0.1 MB): {os.path.join(llm, 'big.json')}" in out
    archived = to / "smoke" / "seed0" / "llm"
    assert (archived / RESULTS_FILE).exists() and (archived / "employee" / "metrics.jsonl").exists()
    assert (archived / "evaluation" / "test_games.jsonl").exists()
    assert (to / "smoke" / "seed1" / table1.BASELINE_FILE).exists()
    for absent in ("data", os.path.join("employee", "checkpoints"), "big.json",
                   os.path.join("latents", "latents.npz")):  # fmt: skip
        assert not (archived / absent).exists(), absent
    assert not (to / "smoke" / "seed0" / "hand" / "employee").exists()  # a link: not copied
    manifest = json.loads((to / archive_runs.MANIFEST).read_text())
    assert manifest["runs"][os.path.join("smoke", "seed0", "llm")] == CLEAN | {"from": llm}
    relative = os.path.join("smoke", "seed0", "llm", RESULTS_FILE)
    assert manifest["files"][relative] == archive_runs.sha256(os.path.join(llm, RESULTS_FILE))
    # Table 1 from the archive: the same table, PPO's test cells included.
    tables = {}
    for name, where in (("runs", root), ("archive", to)):
        assert table1.main(_argv(where, results, 0, 1)) == 0
        data = json.loads((results / "table1_smoke.json").read_text())
        tables[name] = (data["table"], data["ordering"], data["by_plan_length"])
    assert tables["archive"] == tables["runs"]
    assert tables["archive"][0]["ppo"]["test"]["n"] == 2
    # Figs. 4-5 from the archive: what is cached is drawn, the rest left out (no checkpoint
    # to measure), nothing is loaded.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path, drawn = figures.fig5(str(to), "smoke", [0, 1], ["llm", "hand"], plt, str(results))
    assert path and drawn == {"llm-seed0": points}
    archived_hand = common.run_folder(str(to), "smoke", 0, "hand")
    assert f"Fig. 5: {archived_hand} has neither" in capsys.readouterr().err
    assert figures.manager_checkpoint_points(str(archived), compute=True) is None
    # Again: nothing new to copy. A run of other contents under the same name: refused,
    # before anything is copied.
    assert archive_runs.main(argv) == 0
    assert "0 files copied" in capsys.readouterr().out
    with open(os.path.join(llm, RESULTS_FILE), "a") as fp:
        fp.write(" ")
    new = common.run_folder(str(root), "smoke", 1, "noqty")
    _write_run(root, 1, "noqty", _sets(0.1, 0.1))
    assert archive_runs.main(argv) == 2
    err = capsys.readouterr().err
    assert f"{to / relative} (from {os.path.join(llm, RESULTS_FILE)})" in err
    assert not os.path.exists(common.run_folder(str(to), "smoke", 1, "noqty")), new
    # An archived file deleted since: the manifest still holds what it was.
    os.remove(to / relative)
    assert archive_runs.main(argv) == 2
    assert not (to / relative).exists()


def test_ppo_flat_scores_each_seed_on_its_own_split_and_a_shared_set_once():
    calls = []

    def run(params, pool, keys):  # a made-up policy that solves the games marked 1
        calls.append(pool)
        solved = np.broadcast_to(pool, (len(ppo_flat.SEEDS), pool.size))
        return solved, np.ones_like(solved), np.zeros_like(solved)

    lengths = np.array([1, 1, 1, 1])
    adapt = (np.array([1, 0, 0, 0]), lengths)
    sets = {seed: {"test": (np.array([1] * seed + [0] * (4 - seed)), lengths), "adapt": adapt}
            for seed in ppo_flat.SEEDS}  # fmt: skip
    rows = ppo_flat.evaluate(run, None, sets)
    for k in ppo_flat.SEEDS:  # seed k's split holds k solvable games of 4
        assert rows[str(k)]["test"]["success"] == k / 4
        assert rows[str(k)]["test"]["solved"] == "1" * k + "0" * (4 - k)  # per game, in order
    assert all(rows[str(k)]["adapt"]["success"] == 0.25 for k in ppo_flat.SEEDS)
    assert len(calls) == len(ppo_flat.SEEDS) + 1  # one run per test split, one for ADaPT


def test_ppo_flat_says_per_seed_where_its_test_games_come_from(tmp_path):
    data = tmp_path / "cpu" / "seed1" / "llm" / "data"
    os.makedirs(data)
    (data / "manifest.json").write_text("{}")
    assert ppo_flat.held_out_source(str(tmp_path), 1) == {"kind": "pipeline", "seed": 1,
                                                           "data": str(data),
                                                           "preset": "cpu"}  # fmt: skip
    assert ppo_flat.held_out_source(str(tmp_path), 2)["kind"] == "reference"
    text = ppo_flat.source_text({str(k): ppo_flat.held_out_source(str(tmp_path), k)
                                 for k in (1, 2)})  # fmt: skip
    assert text.startswith(f"seed 1: its cpu pipeline test split ({data}); seed 2: reference")
    # The quick preset scores on the quick pipeline's split, never on the cpu one's.
    assert ppo_flat.held_out_source(str(tmp_path), 1, "quick")["kind"] == "reference"
    quick = tmp_path / "quick" / "seed1" / "llm" / "data"
    os.makedirs(quick)
    (quick / "manifest.json").write_text("{}")
    source = ppo_flat.held_out_source(str(tmp_path), 1, "quick")
    assert source == {"kind": "pipeline", "seed": 1, "data": str(quick), "preset": "quick"}
    assert ppo_flat.source_text({"1": source}).startswith("seed 1: its quick pipeline test")
    assert ppo_flat.PRESETS["quick"] == ppo_flat.PRESETS["cpu"]  # the same training


def test_table1_drops_a_ppo_test_cell_played_on_another_number_of_games():
    rows = {"random": {"test": {"games": 100, "success": 0.2}}}
    ppo = {
        "ppo": {"test": {"games": 1000, "success": 0.1}, "adapt": {"games": 200}},
        "ppo-masked": {"test": {"games": 1000, "success": 0.3}, "adapt": {"games": 200}},
    }
    assert table1.unequal_test_games(ppo, rows) == 1000
    assert all("test" not in r and r["adapt"] == {"games": 200} for r in ppo.values())
    same = {"ppo": {"test": {"games": 100, "success": 0.1}}}
    assert table1.unequal_test_games(same, rows) is None
    assert same["ppo"]["test"]["games"] == 100


def test_ppo_flat_table_gives_the_sample_std_and_none_for_one_seed():
    def seeds(*rates):
        split = {f"{lo}-{hi}": {"games": 0, "success": None} for lo, hi in ppo_flat.PLAN_BINS}
        return {str(k): {"test": {"success": r, "by_plan_length": split}}
                for k, r in enumerate(rates)}  # fmt: skip

    data = {"preset": "smoke", "test_source": "made up", "settings": {}, "train_seeds": "0..1",
            "git": CLEAN, "date": "today",
            "variants": {v: {"per_seed": rates, "timing": {"env_steps_per_s": 1.0}}
                         for v, rates in (("plain", seeds(0.1, 0.2, 0.3)),
                                          ("masked", seeds(0.4)))}}  # fmt: skip
    meta = common.provenance([], common.now(), 0.0)
    table = ppo_flat.markdown(data, meta)
    assert "| PPO without action mask, greedy | 0.200 ± 0.100 (n=3) | - |" in table
    assert "| PPO with action mask, greedy | 0.400 (n=1) | - |" in table
    assert "sampled |" not in table  # a file made before the sampled evaluation
    data["variants"]["masked"]["per_seed_sampled"] = seeds(0.5, 0.7)
    data["floors"] = {"random-masked": {"per_seed": seeds(0.3, 0.3, 0.3)}}
    table = ppo_flat.markdown(data, meta)
    assert "| PPO with action mask, sampled | 0.600 ± 0.141 (n=2) | - |" in table
    assert (
        "| random allowed action (uniform over the mask) | 0.300 ± 0.000 (n=3) | - | - |" in table
    )


def test_manager_rl_sign_test_counts_the_differing_games():
    # Games 0-2 gained, game 3 lost, games 4-5 the same: 3 wins, 1 loss, of 4 that differ.
    found = manager_rl.sign_test("000101", "111001")
    assert (found["wins"], found["losses"]) == (3, 1)
    assert found["p_two_sided"] == pytest.approx(2 * (1 + 4) / 16)  # P(X <= 1), X ~ B(4, .5)
    assert manager_rl.sign_test("0101", "0101")["p_two_sided"] == 1.0
    assert manager_rl.sign_test(None, "01") is None
    with pytest.raises(ValueError, match="2 and 3 games"):
        manager_rl.sign_test("01", "011")


def test_manager_rl_variant_changes_only_its_fields():
    from scope_jax.presets import get_preset

    budget = get_preset("cpu").budget
    longer = manager_rl.variant_budget(budget, "longer")
    assert longer.manager_cem.iterations == 60
    assert longer.manager_cem.cem.kept_failure_weight == 0.0
    # Everything else, the manager CEM's other options included, is the preset's.
    import dataclasses

    back = dataclasses.replace(
        longer.manager_cem,
        iterations=budget.manager_cem.iterations,
        cem=dataclasses.replace(longer.manager_cem.cem, kept_failure_weight=1.0),
    )
    assert dataclasses.replace(longer, manager_cem=back) == budget
    assert manager_rl.variant_budget(budget, "preset") == budget


def test_manager_rl_variant_folder_links_all_but_the_redone_stages(tmp_path):
    base = tmp_path / "run"
    for part in ("data", "autoencoder", "manager", "manager_cem", "evaluation"):
        (base / part).mkdir(parents=True)
    (base / "run.json").write_text(json.dumps({"preset": "smoke", "seed": 0}))
    out = manager_rl.variant_folder(str(base), "kept0")
    assert out.endswith("run-mrl-kept0")
    assert os.path.islink(os.path.join(out, "manager")) and os.path.isdir(os.path.join(out, "data"))
    assert not os.path.lexists(os.path.join(out, "manager_cem"))
    assert not os.path.lexists(os.path.join(out, "evaluation"))
    assert json.loads(open(os.path.join(out, "run.json")).read())["seed"] == 0


def test_manager_rl_eval_games_changes_only_the_manager_cem_measure():
    from scope_jax.presets import get_preset

    budget = get_preset("quick").budget
    more = manager_rl.with_eval_games(budget, 256)
    assert more.manager_cem.eval_games == 256 and budget.manager_cem.eval_games == 32
    assert dataclasses.replace(more, manager_cem=budget.manager_cem) == budget
    # A variant keeps the games asked for.
    assert manager_rl.variant_budget(more, "longer").manager_cem.eval_games == 256


def test_manager_rl_weaker_start_redoes_the_manager_on_fewer_examples(tmp_path):
    from scope_jax.presets import get_preset

    budget = get_preset("cpu").budget
    fewer = manager_rl.with_manager_examples(budget, 2_000)
    assert fewer.manager.examples == 2_000
    assert dataclasses.replace(fewer, manager=budget.manager) == budget
    base = tmp_path / "run"
    for part in ("data", "autoencoder", "ewm", "employee", "manager", "manager_cem"):
        (base / part).mkdir(parents=True)
    (base / "run.json").write_text(json.dumps({"preset": "smoke", "seed": 0}))
    out = manager_rl.weaker_manager_folder(str(base), 2_000)
    assert out.endswith("run-mgr2000")
    # The manager trains there; what it does not feed is the run's own.
    for part in ("data", "autoencoder", "ewm", "employee"):
        assert os.path.islink(os.path.join(out, part))
    for part in ("manager", "manager_cem", "evaluation"):
        assert not os.path.lexists(os.path.join(out, part))
    # A variant made from it links the weaker manager, not the run's.
    (tmp_path / "run-mgr2000" / "manager").mkdir()
    variant = manager_rl.variant_folder(out, "lr1e-3-select")
    assert os.path.realpath(os.path.join(variant, "manager")) == os.path.realpath(
        os.path.join(out, "manager")
    )
    select = manager_rl.variant_budget(fewer, "lr1e-3-select").manager_cem.cem
    assert select.select_over_greedy and select.kept_failure_weight == 0.0


def test_a_result_file_records_the_code_as_it_was_when_the_script_started(monkeypatch):
    # A commit made while a long script runs must not relabel what it writes: the code
    # version is read once, when `common` is imported (the scripts' first import).
    import scope_jax.provenance

    later = {"commit": "0" * 40, "dirty": True}
    assert common.CODE_AT_START != later
    monkeypatch.setattr(scope_jax.provenance, "code_version", lambda: later)
    meta = common.provenance([], common.now(), 0.0)
    assert meta["code"] == common.CODE_AT_START


def test_readme_tables_regenerates_the_marked_sections_and_checks_them(tmp_path, capsys):
    results, docs = tmp_path / "experiments" / "results", tmp_path / "experiments"
    results.mkdir(parents=True)
    (results / "table1_cpu.md").write_text("# Table 1\n\n| a | b |\n|---|---|\n| 1 | 2 |\n")
    (results / "fig6.md").write_text("no title\n")
    readme = docs / "README.md"
    prose = "# Experiments\n\nSome prose, kept as it is.\n\n"
    readme.write_text(prose + "<!-- results:table1_cpu -->\nhand-copied 0.441\n"
                      "<!-- /results:table1_cpu -->\n\nMore prose.\n"
                      "<!-- results:fig6 --><!-- /results:fig6 -->\n")  # fmt: skip
    argv = ["--results", str(results), str(readme)]
    assert readme_tables.main(["--check", *argv]) == 1
    assert "out of date (sections: table1_cpu, fig6)" in capsys.readouterr().err
    assert "hand-copied" in readme.read_text()  # --check changes nothing
    assert readme_tables.main(argv) == 0
    text = readme.read_text()
    assert text.startswith(prose) and text.endswith("<!-- /results:fig6 -->\n")
    assert "hand-copied" not in text and "# Table 1" not in text  # the README has its heading
    note = ("<!-- generated by experiments/readme_tables.py from results/table1_cpu.md: edit "
            "the script that writes it, not this section -->")  # fmt: skip
    assert (f"<!-- results:table1_cpu -->\n{note}\n\n| a | b |\n|---|---|\n| 1 | 2 |\n"
            "<!-- /results:table1_cpu -->\n\nMore prose.") in text  # fmt: skip
    assert "\nno title\n<!-- /results:fig6 -->" in text
    assert readme_tables.main(["--check", *argv]) == 0
    assert readme_tables.main(argv) == 0 and readme.read_text() == text  # nothing to redo
    # A new result makes the README stale again.
    (results / "fig6.md").write_text("new numbers\n")
    assert readme_tables.main(["--check", *argv]) == 1
    # Broken markers and missing result files are errors, and nothing is written.
    for bad, message in (("<!-- results:fig6 -->\n", "'fig6' is never closed"),
                         ("<!-- /results:fig6 -->\n", "closes no open section"),
                         ("<!-- results:nothing -->\n<!-- /results:nothing -->\n",
                          "no result file"),
                         ("<!-- results:a -->\n<!-- results:b -->\n",
                          "opens inside 'a'")):  # fmt: skip
        readme.write_text(prose + bad)
        assert readme_tables.main(argv) == 2
        assert message in capsys.readouterr().err and readme.read_text() == prose + bad


def test_the_readmes_are_up_to_date_with_the_result_files():
    # Every marked section of README.md and experiments/README.md is what the committed
    # result files give (`python experiments/readme_tables.py` regenerates them).
    assert readme_tables.main(["--check"]) == 0


def _manager_cem_result(folder, before, after, solved_before=None, solved_after=None):
    os.makedirs(os.path.join(folder, "manager_cem"), exist_ok=True)

    def held(success, solved):
        out = {"games": 4, "success": success, "subgoal_success": 0.5, "mwm_success": success}
        return out if solved is None else out | {"solved": solved, "mwm_solved": solved}

    metrics = {"heldout_true_env_before": held(before, solved_before),
               "heldout_true_env_after": held(after, solved_after), "iterations": 2}  # fmt: skip
    with open(os.path.join(folder, "manager_cem", "result.json"), "w") as fp:
        json.dump({"metrics": metrics, "wall_s": 60.0}, fp)
    with open(os.path.join(folder, "manager_cem", "metrics.jsonl"), "w") as fp:
        fp.write('{"iteration": 1, "success": 0.5}\n{"iteration": 2, "success": 0.75}\n')


def test_manager_rl_main_tabulates_the_base_and_each_variant(tmp_path, monkeypatch):
    base = tmp_path / "run"
    for part in ("data", "autoencoder"):
        (base / part).mkdir(parents=True)
    (base / "run.json").write_text(json.dumps({"preset": "smoke", "seed": 0, "subgoals": "llm"}))
    _manager_cem_result(str(base), 0.5, 0.25)  # made before per-game outcomes existed
    import scope_jax.data.storage as storage
    import scope_jax.pipeline.stages as stages

    trained = []

    def fake_run_stages(models, dataset, out, seed, budget, wanted, progress=True):
        trained.append((out, budget.manager_cem.cem.kept_failure_weight, wanted))
        _manager_cem_result(out, 0.5, 0.75, "0101", "1101")

    monkeypatch.setattr(storage, "load_dataset", lambda path: None)
    monkeypatch.setattr(stages, "run_stages", fake_run_stages)
    results = tmp_path / "results"
    results.mkdir()
    monkeypatch.setattr(manager_rl, "RESULTS", str(results))
    assert manager_rl.main(["--run", str(base), "--variants", "kept0", "--quiet"]) == 0
    assert trained == [(str(base) + "-mrl-kept0", 0.0, ("manager_cem",))]
    data = json.loads((results / "manager_rl_smoke_seed0.json").read_text())
    rows = data["variants"]
    assert rows["base"]["gain"] == -0.25 and rows["base"].get("sign_test_after_vs_before") is None
    test = rows["kept0"]["sign_test_after_vs_before"]
    assert (test["wins"], test["losses"], test["p_two_sided"]) == (1, 0, 1.0)
    assert set(data["provenance"]) >= {"commit", "dirty"}
    text = (results / "manager_rl_smoke_seed0.md").read_text()
    assert "| kept0 |" in text and "0.500 -> 0.750 (+0.250)" in text and "1 / 0, 1" in text
    assert (results / "manager_rl_smoke_seed0.png").stat().st_size > 0
    # A tagged set of variants writes its own files and leaves the first set's alone.
    tagged = ["--run", str(base), "--variants", "kept0", "--quiet", "--tag", "b"]
    assert manager_rl.main(tagged) == 0
    assert (results / "manager_rl_smoke_seed0_b.json").exists()
    assert json.loads((results / "manager_rl_smoke_seed0.json").read_text()) == data


def test_ppo_flat_random_floor_over_the_mask_never_moves_invalidly():
    """The floor rows: uniform over the mask only takes actions that succeed (so its
    invalid rate is 0 and it gets items), uniform over all K actions does not."""
    import jax

    from scope_jax.gymnax import TextCraft, make_params

    env = TextCraft()
    pool = make_params(env, n_tasks=8).pool
    runs = {
        masked: jax.jit(
            lambda pool, key, masked=masked: ppo_flat.policy_rollouts(
                env, ppo_flat.random_chooser(env, masked), pool, 12, key
            )
        )(pool, jax.random.key(0))
        for masked in (False, True)
    }
    solved, steps, invalid = (np.asarray(x) for x in runs[True])
    assert (invalid == 0).all() and (steps == np.where(solved, steps, 12)).all()
    assert np.asarray(runs[False][2]).sum() > 0


def test_ewm_agreement_tabulates_both_decisions_and_the_valid_rejected_share():
    import ewm_agreement

    def metrics(n, true_invalid, missed, false_invalid):
        return {"n": n, "true_invalid": true_invalid, "missed_invalid": missed,
                "false_invalid": false_invalid, "accuracy": (n - missed - false_invalid) / n,
                "invalid_share": (true_invalid + missed) / n,
                "invalid_recall": true_invalid / max(true_invalid + missed, 1)}  # fmt: skip

    # 100 actions, 20 invalid: the network misses 15 and rejects 4 of the 80 valid ones.
    alone, gated = metrics(100, 5, 15, 4), metrics(100, 18, 2, 6)
    entry = {"ewm_vs_true_env": alone, "ewm_gated_vs_true_env": gated,
             "ewm_vs_strict_env": alone, "ewm_replay_divergence": 0.25,
             "subgoal_success": 0.5}  # fmt: skip
    rows = ewm_agreement.rows_of({"employee_sampled": entry}, -3.0, "calibrated")
    (row,) = rows
    assert row["valid_rejected"] == 4 / 80 and row["gated_valid_rejected"] == 6 / 80
    assert row["accuracy"] == 0.81 and row["gated_accuracy"] == 0.92
    text = ewm_agreement.table(rows, "run")
    assert "| -3.00 (calibrated) | sampled | 100 | 0.200 | 0.810 | 0.050 | 0.250 | 0.920 " in text


def test_mwm_agreement_rows_give_the_gap_and_the_games_each_side_alone_solves(tmp_path):
    import mwm_agreement

    true_env = {"games": 4, "success": 0.5, "subgoal_success": 0.6, "solved": "1100"}
    # The MWM solves game 2 that the world does not, and loses games 0 and 1.
    row = mwm_agreement.gap_row(true_env, {"mwm_success": 0.25, "mwm_solved": "0010",
                                           "options": {"revert_unreached": False}})  # fmt: skip
    assert row["minus_true_env"] == -0.25 and not row["within_target"]
    assert row["sign_test"]["wins"] == 1 and row["sign_test"]["losses"] == 2
    close = mwm_agreement.gap_row(true_env, {"mwm_success": 0.5, "mwm_solved": "1010",
                                             "options": {}})  # fmt: skip
    assert close["within_target"] and close["minus_true_env"] == 0.0
    with pytest.raises(ValueError, match="3 MWM games against 4"):
        mwm_agreement.gap_row(true_env, {"mwm_success": 0.0, "mwm_solved": "000", "options": {}})
    # The stage's own figures must be repeated game for game, else the script refuses.
    stage = tmp_path / "run" / "manager_cem"
    stage.mkdir(parents=True)
    before = {"solved": "1100", "mwm_solved": "1010"}
    (stage / "result.json").write_text(json.dumps({"metrics": {"heldout_true_env_before": before}}))
    mwm_agreement.check_against_stage(str(tmp_path / "run"), true_env, {"mwm_solved": "1010"})
    with pytest.raises(RuntimeError, match="the MWM's held-out games differ"):
        mwm_agreement.check_against_stage(str(tmp_path / "run"), true_env, {"mwm_solved": "0010"})
    data = {
        "true_env": true_env,
        "folder": "run",
        "rows": {"no-revert": row, "preset": close},
        "command": "python experiments/mwm_agreement.py --run run",
        "machine": "cpu",
        "wall_s": 60.0,
    }
    text = mwm_agreement.table(data)
    assert "| no-revert | an unreached subgoal keeps what its episode did | 0.250 | -0.250 " in text
    assert "| 1 / 2, 1 | no |" in text and "| preset |" in text


def test_employee_budget_folder_links_only_what_the_employee_needs(tmp_path):
    import employee_budget

    run = tmp_path / "run"
    for part in ("data", "autoencoder", "latents", "ewm", "employee", "manager_cem"):
        (run / part).mkdir(parents=True)
    (run / "run.json").write_text('{"preset": "smoke"}')
    out = employee_budget.employee_folder(str(run), 500)
    assert out == str(run) + "-emp500"
    assert sorted(os.listdir(out)) == ["autoencoder", "data", "ewm", "latents", "run.json"]
    assert os.path.realpath(os.path.join(out, "ewm")) == os.path.realpath(run / "ewm")
    assert employee_budget.employee_folder(str(run), 500) == out  # again: nothing changes
    row = {"examples": 500, "success": 0.5, "subgoal_success": 0.25, "invalid_action_rate": 0.1,
           "heldout_exact_match": None, "phi0_subgoal_success_greedy": 0.75,
           "sign_test": {"wins": 3, "losses": 1, "p_two_sided": 0.625}}  # fmt: skip
    text = employee_budget.table({"imitation, 500 examples": row}, "run")
    assert (
        "| imitation, 500 examples | 500 | 0.500 | 3 / 1, 0.62 | 0.250 | 0.100 | - | 0.750 |"
        in text
    )


def test_employee_rl_variants_change_only_the_employee_cem_and_link_its_inputs(tmp_path):
    import argparse
    import dataclasses

    import employee_rl

    from scope_jax.presets import get_preset

    budget = get_preset("cpu").budget
    valid = employee_rl.variant_budget(budget, "valid-steps")
    assert valid.employee_cem.cem.learn_invalid_steps is False
    assert dataclasses.replace(valid, employee_cem=budget.employee_cem) == budget
    assert employee_rl.variant_budget(budget, "true-env").employee_cem.cem.world_model == "true_env"
    assert employee_rl.variant_budget(budget, "preset") == budget
    run = tmp_path / "run"
    for part in ("data", "autoencoder", "latents", "ewm", "employee", "employee_cem", "manager"):
        (run / part).mkdir(parents=True)
    (run / "run.json").write_text('{"preset": "cpu"}')
    out = employee_rl.variant_folder(str(run), "valid-steps")
    assert out == str(run) + "-erl-valid-steps"
    assert sorted(os.listdir(out)) == sorted([*employee_rl.LINKED, "run.json"])
    recovery = employee_rl.variant_budget(budget, "recovery-0.5").employee_cem
    assert recovery.recovery_share == 0.5 and recovery.cem == budget.employee_cem.cem
    assert budget.employee_cem.recovery_share == 0.0  # the presets: Φ0 starts only
    by_length = {"3-4": {"games": 4, "success": 0.75}, "5-8": {"games": 0, "success": None}}
    played = {"success": 0.5, "success_by_plan_length": by_length,
              "sign_test": {"wins": 1, "losses": 3, "p_two_sided": 0.625}}  # fmt: skip
    row = {"about": "x", "heldout_before": 0.852, "heldout_after": 0.8, "heldout_invalid_before":
           0.3, "heldout_invalid_after": 0.4, "ewm_first": 0.81, "ewm_last": None,
           "sets": {"adapt": played}, "wall_s": 120.0,
           "recovery": {"games": 8, "oracle_success": 0.25, "missed": 5, "proposals": 20},
           "train_starts": 12}  # fmt: skip
    text = employee_rl.table({"valid-steps": row}, "run", ["adapt"])
    assert "| valid-steps | x | 0.852 -> 0.800 | 0.300 -> 0.400 | 0.810 -> - | - | 0.500 " in text
    assert "(3-4: 0.750, 5-8: -, 9-16: -, 17+: -) | 1 / 3, 0.62 | 2.0 min |" in text
    assert "won 0.250 and missed 5 of its 20 proposals; 12 starts in all" in text
    assert text.startswith("Employee RL variants on `run` (only `employee_cem` redone)")
    # Without variants the rows are the run's two employees, and the table says so.
    base = {name: {**row, "about": name} for name in ("imitation (the run's)", "run")}
    text = employee_rl.table(base, "run", ["adapt"])
    assert text.startswith("The employees of `run` (nothing redone)")
    parser = argparse.ArgumentParser()
    common.add_variant_arguments(parser, employee_rl.VARIANTS, "run", base_rows_alone=True)
    assert parser.parse_args(["--run", "r"]).variants == []
    strict = argparse.ArgumentParser()
    common.add_variant_arguments(strict, employee_rl.VARIANTS, "run")
    with pytest.raises(SystemExit):
        strict.parse_args(["--run", "r"])


def test_cem_data_probe_arms_and_table():
    import cem_data_probe
    import employee_rl

    from scope_jax.presets import get_preset

    assert set(cem_data_probe.SHARE) == set(cem_data_probe.ARMS)
    assert cem_data_probe.SHARE["demos-all"] == 1.0 and cem_data_probe.SHARE["own"] == 0.0
    budget = get_preset("cpu").budget
    assert budget.employee_cem.cem.demonstration_share == 0.0  # the presets: the paper's CEM
    demos = employee_rl.variant_budget(budget, "demos").employee_cem.cem
    assert demos.demonstration_share == 1.0
    rows = {"imitation": {"about": "no CEM", "success": 0.545},
            "own": {"about": "preset", "heldout_before": 0.852, "heldout_after": 0.842,
                    "ewm_first5": 0.8, "ewm_last5": 0.7, "success": 0.45,
                    "sign_test": {"wins": 13, "losses": 32, "p_two_sided": 0.0066}}}  # fmt: skip
    text = cem_data_probe.table(rows, "run")
    assert "| imitation | no CEM | - | - | 0.545 | - |" in text
    assert "| own | preset | 0.852 -> 0.842 | 0.800 / 0.700 | 0.450 | 13 / 32, 0.0066 |" in text


# -- seeds.py: one preset's whole runs over seeds ---------------------------------------------


def _seed_run_file(results, seed, test, adapt, gain, made_by=CLEAN, preset=None):
    """A hand-made `run_preset.py` result file (no run folder: the bootstrap is not run)."""
    by_length = {length: {"games": 10, "success": test} for length in PLAN_BUCKET_NAMES}
    random_by_length = {length: {"games": 10, "success": 0.1} for length in PLAN_BUCKET_NAMES}

    def one_set(rate):
        return {"success": rate, "random_agent": {"success": 0.2, "solved": _solved(0.2),
                                                  "success_by_plan_length": random_by_length},
                "report": {"invalid": {"invalid_per_attempt": 0.5, "invalid_per_decision": 0.4},
                           "success_by_plan_length": by_length}}  # fmt: skip

    before = _solved(0.5)
    after = _solved(0.5 + gain)
    stages = {
        "evaluation": {"sets": {"test": one_set(test), "adapt": one_set(adapt)}},
        "manager_cem": {"success_gain": gain, "heldout_true_env_before": {
            "success": 0.5, "solved": before, "mwm_success": 0.45, "mwm_minus_true_env": -0.05},
            "heldout_true_env_after": {"success": 0.5 + gain, "solved": after}},
        "employee_cem": {"heldout_true_env_before": {"subgoal_success": 0.8},
                         "heldout_true_env_after": {"subgoal_success": 0.81}},
    }  # fmt: skip
    record = {"run": {"preset": "cpu", "subgoals": "llm", "seed": seed}, "stages": stages,
              "preset": preset or {"name": "cpu"}, "provenance": made_by}  # fmt: skip
    data = {"command": "hand-made", "out": None, "results": record,
            "timings": {"total_this_call": 60.0 * (50 + seed)}}  # fmt: skip
    with open(seeds.run_file(str(results), "cpu", "llm", seed), "w") as fp:
        json.dump(data, fp)


def test_seeds_table_gives_the_sample_std_and_judges_each_target(tmp_path):
    _seed_run_file(tmp_path, 0, 0.60, 0.70, 0.06)
    _seed_run_file(tmp_path, 1, 0.50, 0.66, 0.02)
    assert seeds.main(["--seeds", "0", "1", "--results", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "seeds_cpu_llm.json").read_text())
    test = data["summary"]["test"]["success"]
    assert test["n"] == 2 and test["mean"] == pytest.approx(0.55)
    assert test["std"] == pytest.approx(np.std([0.60, 0.50], ddof=1))
    assert data["summary"]["wall_min"]["values"] == [50.0, 51.0]
    met = {t["target"]: t["met"] for t in data["targets"]}
    assert met["SCOPE >= 0.56 on test, mean of the seeds"] is False  # 0.55
    assert met["SCOPE >= 0.56 on adapt, mean of the seeds"] is True  # 0.68
    assert not any(v for k, v in met.items() if k.startswith("manager CEM"))  # seed 1: +0.02
    assert any(v for k, v in met.items() if k.startswith("MWM"))  # |-0.05| <= 0.05
    sign = data["per_seed"]["0"]["manager_cem"]["sign_test"]
    assert (sign["wins"], sign["losses"]) == (6, 0)  # 0.50 -> 0.56 of 100 nested games
    assert data["beats_random"] == {"test": None, "adapt": None}  # no run folders
    md = (tmp_path / "seeds_cpu_llm.md").read_text()
    assert "| mean ± std (n=2) | 0.550 ± 0.071 |" in md and "not tested" in md


def test_seeds_table_reads_an_experiment_root_with_its_per_game_outcomes(tmp_path):
    """`--root`: the runs of an experiment root (table1.py's layout, or its archive), with
    the per-game outcomes the run files lack, so that "beats the random agent" is tested;
    the wall is the stages' walls summed (a resumed run's last call skipped them)."""
    root, results = tmp_path / "root", tmp_path / "results"
    results.mkdir()
    for seed, test in ((0, 0.6), (1, 0.5)):
        _seed_run_file(results, seed, test, 0.7, 0.0)
        data = json.loads(open(seeds.run_file(str(results), "cpu", "llm", seed)).read())
        folder = root / "cpu" / f"seed{seed}" / "llm"
        (folder / "evaluation").mkdir(parents=True)
        (folder / RESULTS_FILE).write_text(json.dumps(data["results"]))
        (folder / "timings.json").write_text(json.dumps(
            {"autoencoder": 600.0, "manager_cem": 1200.0 + 60 * seed, "total_this_call": 5.0,
             "devices": 1, "skipped": ["autoencoder", "manager_cem"]}))  # fmt: skip
        for name, rate in (("test", test), ("adapt", 0.7)):
            lines = [json.dumps({"success": c == "1"}) for c in _solved(rate)]
            (folder / "evaluation" / f"{name}_games.jsonl").write_text("\n".join(lines) + "\n")
    argv = ["--seeds", "0", "1", "--root", str(root), "--results", str(results), "--tag", "x"]
    assert seeds.main(argv) == 0
    data = json.loads((results / "seeds_cpu_llm_x.json").read_text())
    assert data["root"] == str(root) and data["seeds"] == [0, 1]
    assert data["summary"]["wall_min"]["values"] == [30.0, 31.0]
    assert data["summary"]["test"]["success"]["mean"] == pytest.approx(0.55)
    for name in ("test", "adapt"):  # 0.5-0.7 against the random agent's 0.2, per game
        assert data["beats_random"][name] is not None
        assert data["beats_random"][name]["p_one_sided"] < 0.01
    assert seeds.main([*argv[:1], "0", "1", "2", *argv[3:]]) == 2  # seed 2 is not there


def test_variant_run_waits_for_the_shared_stages_then_runs_as_variant_run_does(
    tmp_path, monkeypatch
):
    import threading

    import variant_run

    from scope_jax.pipeline import run as run_module

    calls = []
    monkeypatch.setattr(run_module, "run_pipeline", lambda *a, **k: calls.append((a, k)) or {})
    base = tmp_path / "cpu" / "seed2" / "llm"
    with pytest.raises(TimeoutError, match="no ewm/result.json"):
        variant_run.run_variant(str(tmp_path), "cpu", 2, "hand", poll_s=0.01, timeout_s=0.05)
    assert calls == []  # nothing ran before the shared stages were there

    def finish_shared():
        (base / "ewm").mkdir(parents=True)
        (base / "ewm" / "result.json").write_text("{}")

    threading.Timer(0.1, finish_shared).start()
    variant_run.run_variant(str(tmp_path), "cpu", 2, "hand", poll_s=0.01, timeout_s=5)
    ((args, kwargs),) = calls
    assert args == ("cpu", str(tmp_path / "cpu" / "seed2" / "hand"), 2, "hand")
    assert kwargs["share_from"] == str(base) and kwargs["resume"] is True
    assert kwargs["dataset_subgoals"] == common.DATASET_SUBGOALS
    variant_run.run_variant(str(tmp_path), "cpu", 2, "llm", poll_s=0.01, timeout_s=0.05)
    assert calls[1][1]["share_from"] is None  # the llm run makes them itself


def test_seeds_table_refuses_mixed_commits_other_presets_and_missing_seeds(tmp_path, capsys):
    _seed_run_file(tmp_path, 0, 0.6, 0.7, 0.0)
    _seed_run_file(tmp_path, 1, 0.6, 0.7, 0.0, made_by={"commit": "beef" * 10, "dirty": False})
    argv = ["--seeds", "0", "1", "--results", str(tmp_path)]
    assert seeds.main(argv) == 2
    assert "seed 1: " + "beef" * 10 in capsys.readouterr().err
    assert seeds.main([*argv, "--allow-mixed-commits"]) == 0
    assert json.loads((tmp_path / "seeds_cpu_llm.json").read_text())["mixed_commits"] is True
    _seed_run_file(tmp_path, 1, 0.6, 0.7, 0.0, preset={"name": "cpu", "other": 1})
    assert seeds.main(argv) == 2
    assert "seeds [1] ran under another preset" in capsys.readouterr().err
    assert seeds.main(["--seeds", "0", "2", "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "run_cpu_llm_seed2.json" in err and "--seed 2" in err


# -- acting.py: the evaluation redone with other acting options --------------------------------


def _evaluation_result(folder, test_solved, adapt_solved, repeated):
    os.makedirs(os.path.join(folder, "evaluation"), exist_ok=True)
    sets = {}
    for name, solved in (("test", test_solved), ("adapt", adapt_solved)):
        sets[name] = {"success": solved.count("1") / len(solved), "subgoals_per_game": 5.0,
                      "random_agent": {"success": 0.25},
                      "report": {"invalid": {"invalid_per_decision": 0.5},
                                 "proposals": {"repeated_share": repeated},
                                 "success_by_plan_length": {"3-4": {"games": 4, "success": 0.5},
                                                            "17+": {"games": 0,
                                                                    "success": None}}}}  # fmt: skip
        with open(common.games_file(folder, name), "w") as fp:
            fp.writelines(json.dumps({"game": g, "success": c == "1"}) + "\n"
                          for g, c in enumerate(solved))  # fmt: skip
    with open(os.path.join(folder, "evaluation", "result.json"), "w") as fp:
        json.dump({"metrics": {"sets": sets}}, fp)


def test_acting_redoes_only_the_evaluation_with_the_option_and_pairs_games(tmp_path, monkeypatch):
    import acting

    base = tmp_path / "run"
    for part in ("data", "autoencoder", "manager_cem"):
        (base / part).mkdir(parents=True)
    (base / "run.json").write_text(json.dumps({"preset": "smoke", "seed": 0, "subgoals": "llm"}))
    _evaluation_result(str(base), "0101", "0011", 0.4)
    import scope_jax.data.storage as storage
    import scope_jax.pipeline.stages as stages

    redone = []

    def fake_run_stages(models, dataset, out, seed, budget, wanted, progress=True):
        redone.append((out, budget.resample_repeats, budget.sampled_retry, wanted))
        _evaluation_result(out, "1101", "0011", 0.1)

    monkeypatch.setattr(storage, "load_dataset", lambda path: None)
    monkeypatch.setattr(stages, "run_stages", fake_run_stages)
    results = tmp_path / "results"
    argv = ["--run", str(base), "--variants", "resample-repeats", "--results", str(results),
            "--quiet"]  # fmt: skip
    assert acting.main(argv) == 0
    from scope_jax.pipeline.run import run_budget

    out = str(base) + "-act-resample-repeats"
    assert redone == [(out, True, run_budget("smoke", "llm").sampled_retry, ("evaluation",))]
    assert os.path.islink(os.path.join(out, "manager_cem"))
    assert not os.path.islink(os.path.join(out, "evaluation"))  # redone there, not linked
    data = json.loads((results / "acting_smoke_seed0.json").read_text())
    test = data["variants"]["resample-repeats"]["sets"]["test"]
    assert (test["sign_test"]["wins"], test["sign_test"]["losses"]) == (1, 0)
    assert data["variants"]["resample-repeats"]["sets"]["adapt"]["sign_test"]["wins"] == 0
    assert test["by_plan_length"] == {"3-4": 0.5}  # a length with no games is left out
    md = (results / "acting_smoke_seed0.md").read_text()
    assert "| resample-repeats |" in md and "| test | 0.750 (0.250) | 1 / 0, 1 |" in md


def test_manager_rl_stage_figures_keep_the_baseline_and_step_sizes_per_iteration(tmp_path):
    stage = tmp_path / "run" / "manager_cem"
    stage.mkdir(parents=True)
    figures = {"games": 4, "success": 0.25, "subgoal_success": 0.5, "solved": "0100"}
    (stage / "result.json").write_text(json.dumps({"wall_s": 1.0, "metrics": {
        "iterations": 2, "heldout_true_env_before": figures,
        "heldout_true_env_after": {**figures, "success": 0.5, "solved": "0110"}}}))  # fmt: skip
    rows = [{"success": 0.5, "greedy_success": 0.25, "improvements": 0.25, "grad_norm": 6.0,
             "update_norm": 0.3},
            {"success": 0.75, "greedy_success": 0.5, "improvements": 0.5, "grad_norm": 5.0,
             "update_norm": 0.2}]  # fmt: skip
    (stage / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    found = manager_rl.stage_figures(str(tmp_path / "run"))
    assert found["mwm_success_per_iteration"] == [0.5, 0.75]
    assert found["greedy_success_per_iteration"] == [0.25, 0.5]
    assert found["improvements_per_iteration"] == [0.25, 0.5]
    assert found["grad_norm_per_iteration"] == [6.0, 5.0]
    assert found["update_norm_per_iteration"] == [0.3, 0.2]
    assert found["gain"] == 0.25
    assert "| v | 5.500 | 0.2500 |" in manager_rl.table({"v": {**found, "about": "x"}}, "run")
    # Without the option the stage logs no baseline, and the figures have none.
    (stage / "metrics.jsonl").write_text(json.dumps({"success": 0.5}) + "\n")
    assert "greedy_success_per_iteration" not in manager_rl.stage_figures(str(tmp_path / "run"))


def test_cem_drift_probe_compares_decoded_texts_as_training_does_and_tabulates():
    """`greedy_exact_match` counts a taught row as reproduced when the greedy decode has the
    same content and EOS (a target stored without its EOS still matches), skips rows of
    weight 0, and the table has one row per arm and checkpoint."""
    from types import SimpleNamespace

    import cem_drift_probe
    import jax.numpy as jnp

    from scope_jax.agents import cem
    from scope_jax.text.tokenizer import EOS

    stored = jnp.array([[7, 8, 0, 0], [7, 9, EOS, 0], [5, 0, 0, 0], [6, 6, 0, 0]])
    decoded = jnp.array([[7, 8, EOS, 0], [7, 8, EOS, 0], [5, EOS, 0, 0], [1, 1, 1, 1]])
    tuples = cem.Tuples(goal=jnp.zeros((4, 2)), state_prev=jnp.zeros((4, 2)),
                        state=jnp.zeros((4, 2)), commands=jnp.full((4, 1), -1),
                        tokens=stored, weight=jnp.array([1.0, 0.5, 1.0, 0.0]))  # fmt: skip
    # The stub decodes the rows it is given as `decoded`'s first rows (the weighted ones).
    greedy = lambda params, inputs: decoded[: inputs.goal.shape[0]]  # noqa: E731
    models = SimpleNamespace(manager=SimpleNamespace(greedy=greedy))
    agent = SimpleNamespace(command_latents=jnp.zeros((3, 2)))
    # Rows 0 and 2 match (EOS added to the stored text), row 1 differs, row 3 has no weight.
    assert cem_drift_probe.greedy_exact_match(models, agent, None, tuples, 10) == 2 / 3
    assert cem_drift_probe.greedy_exact_match(models, agent, None, tuples, 1) == 1.0  # row 0

    point = {"taught_reproduced": 0.98, "heldout_demos_exact": 0.665, "train_demos_exact": 0.771,
             "heldout_true_env": 0.219}  # fmt: skip
    data = {"command": "hand-made", "machine": "here", "wall_s": 60.0, "n_rollouts": 128,
            "rollouts": "greedy", "folder": "run", "rollout_metrics": {"success": 0.594},
            "learning_rate": 1e-3, "games": 256,
            "arms": {arm: {"about": cem_drift_probe.ABOUT[arm],
                           "curve": {"0": point, "20": point | {"heldout_true_env": 0.18}},
                           "sign_test": {"wins": 14, "losses": 24, "p_two_sided": 0.14}}
                     for arm in ("own", "demos")}}  # fmt: skip
    text = cem_drift_probe.table(data, [0, 20])
    assert "(the method) | 20 | 0.980 | 0.665 | 0.771 | 0.180 |" in text
    assert "- demos: 14 / 24, p 0.14" in text and text.count("| demos |") == 2


def test_manager_headroom_counts_improvable_games_and_best_of_k():
    """Best-of-k is the share of games with a success among their first k rollouts;
    improvable games are those the greedy manager fails and some rollout solves, and
    greedy-only the reverse; the table has one row per set and world."""
    import manager_headroom

    greedy = np.array([True, False, False, True])
    sampled = np.array([[False, False, True, False],  # greedy solves; the 3rd rollout too
                        [False, True, False, False],  # improvable, found at k = 2
                        [False, False, False, False],  # nobody solves it
                        [False, False, False, False]])  # greedy only  # fmt: skip
    assert manager_headroom.powers_of_two(4) == [1, 2, 4]
    assert manager_headroom.powers_of_two(6) == [1, 2, 4, 6]
    row = manager_headroom.headroom(greedy, sampled, [1, 2, 4])
    assert row["best_of"] == {"1": 0.0, "2": 0.25, "4": 0.5}
    assert row["improvable"] == 0.25 and row["greedy_only"] == 0.25
    assert row["greedy"] == 0.5 and row["sampled_mean"] == 2 / 16 and row["games"] == 4
    assert row["per_game"] == {"greedy": [1, 0, 0, 1], "rollouts_solved": [1, 1, 0, 0]}
    # Paired over the same games: game 2 gains two solving rollouts, game 0 loses one.
    after = manager_headroom.headroom(greedy, np.array([[False] * 4, [False, True, False, False],
                                                        [True, True, False, False],
                                                        [False] * 4]), [4])  # fmt: skip
    paired = manager_headroom.paired_rollouts(row, after)
    assert paired == {"games": 4, "change": 1 / 16, "wins": 1, "losses": 1, "p_two_sided": 1.0}
    with pytest.raises(ValueError, match="not the same games"):
        fewer = manager_headroom.headroom(greedy[:2], sampled[:2], [4])
        manager_headroom.paired_rollouts(row, fewer)

    data = {"command": "hand-made", "machine": "here", "wall_s": 60.0, "folder": "run",
            "stage": "manager", "k": 4, "exploration": 0.1, "train_starts": "phi0",
            "rows": {"heldout/true_env": row | {"evaluation_greedy": 0.5},
                     "train/mwm": row}}  # fmt: skip
    text = manager_headroom.table(data)
    assert (
        "| heldout/true_env | 4 | 0.500 (evaluation 0.500) | 0.125 | 0.000 | 0.250 | 0.500 "
        "| 0.250 | 0.250 |" in text
    )
    assert "| train/mwm | 4 | 0.500 | 0.125 |" in text and "best of 4" in text
    assert "Partial" not in text and "Partial" in manager_headroom.table(data | {"complete": False})
    assert "greedy replays" not in text
    # The greedy manager replayed: game 1's rollout success is found by a replay too (the
    # employee's luck), so only what no replay finds counts beyond them.
    repeats = np.array([[True, False, False, False], [False, False, True, False],
                        [False] * 4, [True, False, False, False]])  # fmt: skip
    extra = manager_headroom.repeats_row(repeats, sampled, [1, 2, 4])
    assert extra == {"greedy_best_of": {"1": 0.5, "2": 0.5, "4": 0.75},
                     "improvable_beyond_greedy_repeats": 0.0}  # fmt: skip
    lonely = manager_headroom.repeats_row(np.zeros((4, 4), bool), sampled, [4])
    assert lonely["improvable_beyond_greedy_repeats"] == 0.5  # games 0 and 1
    text = manager_headroom.table(data | {"rows": {"heldout/true_env": row | extra}})
    assert "| heldout/true_env | 0.500 | 0.500 | 0.750 | 0.250 | 0.000 |" in text


def test_manager_headroom_loads_a_run_with_the_budget_its_variants_made(tmp_path):
    """`--employee-cem V` and `--manager-variant W` compose as employee_rl.py and
    manager_rl.py compose them, so a folder made by either loads with its own stages."""
    import employee_rl
    import manager_headroom

    from scope_jax.pipeline.run import run_budget

    (tmp_path / "run.json").write_text(json.dumps({"preset": "cpu", "subgoals": "llm"}))
    preset = run_budget("cpu", "llm")
    assert manager_headroom.made_with(str(tmp_path), None, None) is None
    both = manager_headroom.made_with(str(tmp_path), "lr1e-5", "lr1e-3")
    assert both == manager_rl.variant_budget(employee_rl.variant_budget(preset, "lr1e-5"), "lr1e-3")
    assert both.employee_cem != preset.employee_cem and both.manager_cem != preset.manager_cem
    only = manager_headroom.made_with(str(tmp_path), None, "lr1e-3")
    assert only.employee_cem == preset.employee_cem
    with pytest.raises(SystemExit, match="holds no run"):
        manager_headroom.made_with(str(tmp_path / "nothing"), "lr1e-5", None)


def test_manager_ceiling_oracle_names_the_subgoal_after_the_last_satisfied_one():
    """The demonstration-subgoal oracle proposes the row after the last subgoal row the
    inventory satisfies (every named item held in at least its count): the first when
    none is, the goal after the last; an earlier row consumed by a later craft does not
    send it back. A game is the manager's loss when the oracle solves it and the greedy
    manager does not, the employee's when the oracle fails."""
    import types

    import jax
    import jax.numpy as jnp
    import manager_ceiling

    from scope_jax.agents import policies
    from scope_jax.agents.rollout import AgentView
    from scope_jax.text.tokenizer import default_tokenizer

    # logs: 2, then planks: 4 (consuming the logs), then unused padding; item 3 the goal.
    sequence = jnp.array([[2, 0, 0, 0], [0, 4, 0, 0], [0, 0, 0, 0]], jnp.int32)
    models, tables = types.SimpleNamespace(length=30), default_tokenizer().tables

    def pick(counts, n=2):
        counts = jnp.array(counts, jnp.int32)
        oracle = policies.demonstration_manager(models, tables, sequence, sequence, n, 3)
        view = AgentView(counts=counts, prev_counts=counts, target=counts, goal=jnp.int32(3),
                         commands=jnp.full((4,), -1, jnp.int32))  # fmt: skip
        _, seen, true, ok = oracle(jax.random.key(0), view)
        assert bool(ok) and (np.asarray(seen) == np.asarray(true)).all()
        return np.asarray(true).tolist()

    assert pick([0, 0, 0, 0]) == [2, 0, 0, 0]
    assert pick([1, 0, 5, 0]) == [2, 0, 0, 0]  # one log of two: not satisfied
    assert pick([2, 0, 0, 0]) == [0, 4, 0, 0]
    assert pick([0, 4, 0, 0]) == [0, 0, 0, 1]  # the logs consumed, the planks held: goal
    assert pick([0, 0, 0, 0], n=0) == [0, 0, 0, 1]  # no subgoals: the goal
    greedy = np.array([True, False, False, True])
    oracle = np.array([True, True, False, False])
    assert manager_ceiling.losses(greedy, oracle) == {
        "manager_loss": 0.25, "employee_loss": 0.5, "employee_loss_greedy_fails": 0.25,
        "greedy_only": 0.25}  # fmt: skip


def test_goal_coverage_splits_games_by_goal_seen_in_train_and_counts_instances():
    """Games group by whether their goal occurs in the train split; a task instance is
    the goal with its set of commands (slot order ignored), and the instance-weighted
    success counts every distinct instance once; the plan-length buckets and the
    most-lost goals read the same games."""
    import goal_coverage

    goals = [1, 1, 1, 2, 3]
    # The first three are one instance (the same commands in another slot order).
    commands = [[5, 6, -1], [6, 5, -1], [5, -1, 6], [7, -1, -1], [8, 9, -1]]
    success = [False, False, False, True, False]
    random = [True, True, True, False, False]
    lengths = [3, 4, 3, 6, 20]
    names = {1: "one", 2: "two", 3: "three"}
    out = goal_coverage.coverage(goals, commands, success, random, lengths, {2, 3}, names)
    assert out["all"] == {
        "games": 5, "instances": 3, "goals": 3, "success": 0.2, "random_success": 0.6,
        "instance_weighted_success": 1 / 3, "most_games_of_one_instance": 3}  # fmt: skip
    unseen = out["groups"][goal_coverage.UNSEEN]
    assert (unseen["games"], unseen["instances"], unseen["success"], unseen["random_success"]) == (
        3, 1, 0.0, 1.0)  # fmt: skip
    seen = out["groups"][goal_coverage.SEEN]
    assert (seen["games"], seen["success"], seen["instance_weighted_success"]) == (2, 0.5, 0.5)
    shallow = out["by_plan_length"]["3-4"]
    assert shallow[goal_coverage.UNSEEN]["games"] == 3 and shallow[goal_coverage.SEEN]["games"] == 0
    assert out["by_plan_length"]["17+"]["all"]["games"] == 1
    assert out["by_plan_length"]["5-8"][goal_coverage.SEEN]["success"] == 1.0
    assert out["most_lost_goals"][0] == {"goal": "one", "lost": 3, "games": 3,
                                         "seen_in_train": False}  # fmt: skip
    assert [g["goal"] for g in out["most_lost_goals"]] == ["one", "three"]


def _run_with_games(folder, solved, goals=None, commit="abc"):
    os.makedirs(folder / "evaluation")
    goals = goals or [f"goal {g}" for g in range(len(solved))]
    rows = [{"game": g, "goal": goal, "success": bool(x), "subgoals": 1, "subgoals_reached": x}
            for g, (x, goal) in enumerate(zip(solved, goals, strict=True))]  # fmt: skip
    (folder / "evaluation" / "adapt_games.jsonl").write_text(
        "".join(json.dumps(r) + "\n" for r in rows)
    )
    (folder / RESULTS_FILE).write_text(json.dumps({
        "provenance": {"commit": commit, "dirty": False},
        "run": {"preset": "smoke", "seed": 0, "subgoals": "llm"}}))  # fmt: skip


def test_compare_runs_tests_two_runs_on_the_same_games_and_refuses_others(tmp_path, capsys):
    a, b, other = tmp_path / "a", tmp_path / "b", tmp_path / "other"
    _run_with_games(a, [1, 1, 0, 0, 0, 0, 1, 0])
    _run_with_games(b, [1, 0, 1, 1, 1, 1, 1, 0], commit="def")  # wins 4 games, loses 1
    results = tmp_path / "results"
    argv = ["--a", str(a), "--b", str(b), "--set", "adapt", "--results", str(results)]
    assert compare_runs.main(argv) == 0
    data = json.loads((results / "compare_adapt.json").read_text())
    assert data["a"]["success"] == 3 / 8 and data["b"]["success"] == 6 / 8
    assert data["sign_test_b_vs_a"] == {"wins": 4, "losses": 1, "p_two_sided": 0.375}
    assert data["bootstrap_b_over_a"]["difference"] == pytest.approx(3 / 8)
    assert data["a"]["made_by"]["commit"] == "abc" and data["b"]["made_by"]["commit"] == "def"
    table = (results / "compare_adapt.md").read_text()
    assert "B solves 4 that A does not, A 1 that B does not, p = 0.38" in table
    # Other games (a goal differs at game 2), or a run without the set: refused, named.
    _run_with_games(other, [1] * 8, goals=[f"goal {g}" if g != 2 else "x" for g in range(8)])
    assert compare_runs.main(["--a", str(a), "--b", str(other), "--results", str(results)]) == 2
    assert "game 2" in capsys.readouterr().err
    argv = ["--a", str(a), "--b", str(b), "--set", "test", "--results", str(results)]
    assert compare_runs.main(argv) == 2
    assert "test_games.jsonl not found" in capsys.readouterr().err


def test_compare_runs_pools_pairs_of_runs_over_seeds(tmp_path, capsys):
    """Several --a / --b runs pair in order; the pooled figures are over all their games."""
    a0, b0, a1, b1 = (tmp_path / n for n in ("a0", "b0", "a1", "b1"))
    _run_with_games(a0, [1, 1, 0, 0, 0, 0, 1, 0])
    _run_with_games(b0, [1, 0, 1, 1, 1, 1, 1, 0], commit="def")  # +4 / -1
    _run_with_games(a1, [0, 0, 1, 1], goals=["p", "q", "r", "s"])
    _run_with_games(b1, [1, 0, 1, 0], goals=["p", "q", "r", "s"], commit="def")  # +1 / -1
    results = tmp_path / "results"
    argv = ["--a", str(a0), str(a1), "--b", str(b0), str(b1), "--name", "two",
            "--results", str(results)]  # fmt: skip
    assert compare_runs.main(argv) == 0
    data = json.loads((results / "compare_two.json").read_text())
    assert data["games"] == 12 and len(data["pairs"]) == 2
    assert data["a_success"] == pytest.approx(5 / 12) and data["b_success"] == pytest.approx(8 / 12)
    assert data["sign_test_b_vs_a"]["wins"] == 5 and data["sign_test_b_vs_a"]["losses"] == 2
    assert data["bootstrap_b_over_a"]["difference"] == pytest.approx(3 / 12)
    assert data["pairs"][1]["sign_test_b_vs_a"] == {"wins": 1, "losses": 1, "p_two_sided": 1.0}
    table = (results / "compare_two.md").read_text()
    assert "| 1 |" in table and "B solves 5 that A does not, A 2 that B does not" in table
    # Unequal numbers of runs, or a pair on other games: refused, named.
    assert compare_runs.main(["--a", str(a0), str(a1), "--b", str(b0),
                              "--results", str(results)]) == 2  # fmt: skip
    assert "give one B run for each A run" in capsys.readouterr().err
    assert compare_runs.main(["--a", str(a0), str(a1), "--b", str(b1), str(b0),
                              "--results", str(results)]) == 2  # fmt: skip


def test_budget_probe_reads_budgets_as_proposals_by_steps_and_names_a_bad_one():
    import argparse

    import budget_probe

    assert budget_probe.parse_budget("20x8") == (20, 8)
    assert budget_probe.budget_name((10, 16)) == "10x16"
    with pytest.raises(argparse.ArgumentTypeError, match="PxS.*'20'"):
        budget_probe.parse_budget("20")
    with pytest.raises(argparse.ArgumentTypeError, match="'0x8'"):
        budget_probe.parse_budget("0x8")


def test_subgoal_fit_pools_the_lost_games_over_the_seeds_that_have_the_pair():
    import subgoal_fit

    def cell(lost, share):
        return {"games": 10, "lost": lost, "won": 1, "all_proposals": share, "stalled": share}

    per_seed = [{"lost_to": {"llm<flat": {"3-4": cell(1, 1.0)}}},
                {"lost_to": {"llm<flat": {"3-4": cell(3, 0.0)}}},
                {"lost_to": {}}]  # fmt: skip
    out = subgoal_fit.pool_losses(per_seed)["llm<flat"]
    assert out["seeds"] == 2
    assert out["buckets"]["3-4"] == {"games": 20, "lost": 4, "won": 2, "all_proposals": 0.25,
                                     "stalled": 0.25}  # fmt: skip


def test_subgoal_fit_averages_seeds_and_leaves_out_empty_buckets():
    import subgoal_fit

    per_seed = [{"3-4": {"x": 0.5}, "17+": {"x": None}}, {"3-4": {"x": 1.0}, "17+": {"x": 0.2}}]
    out = subgoal_fit.mean_over_seeds(per_seed, ("x",))
    assert out["3-4"]["x"]["mean"] == 0.75 and out["3-4"]["x"]["n"] == 2
    assert out["17+"]["x"]["values"] == [0.2] and out["17+"]["x"]["std"] is None


def test_an_archive_keeps_a_variants_shared_stages_where_they_link_into_an_unfinished_run(
    tmp_path,
):
    """A variant whose autoencoder links into an `llm` run that was stopped after its shared
    stages gets that stage archived with it (nothing else would archive it); a link into a
    finished run is still left to that run's own copy, and datasets are never kept."""
    root = tmp_path / "runs"
    llm = common.run_folder(str(root), "smoke", 0, "llm")
    hand = common.run_folder(str(root), "smoke", 0, "hand")
    for stage in ("autoencoder", "data"):
        os.makedirs(os.path.join(llm, stage))
        with open(os.path.join(llm, stage, "result.json"), "w") as fp:
            fp.write("{}")
    os.makedirs(os.path.join(hand, "evaluation"))
    for stage in ("autoencoder", "data"):
        os.symlink(os.path.join(llm, stage), os.path.join(hand, stage))
    with open(os.path.join(hand, RESULTS_FILE), "w") as fp:
        json.dump({"provenance": CLEAN}, fp)
    assert archive_runs.links_to_unfinished_runs(hand) == ["autoencoder"]
    plan = archive_runs.planned_copies(str(root), "smoke", [0], str(tmp_path / "a"), 10**6)
    targets = {os.path.relpath(t, tmp_path / "a") for _, t in plan["pairs"]}
    assert os.path.join("smoke", "seed0", "hand", "autoencoder", "result.json") in targets
    assert not any("data" in t.split(os.sep) or "llm" in t.split(os.sep) for t in targets)
    with open(os.path.join(llm, RESULTS_FILE), "w") as fp:  # the llm run finished after all
        json.dump({"provenance": CLEAN}, fp)
    assert archive_runs.links_to_unfinished_runs(hand) == []


def test_table1_with_partial_seeds_gives_each_row_its_own_seeds(tmp_path, capsys):
    """Seed 1 without its flat run: left out whole by default; with --partial-seeds it gives
    its other rows, the flat row is over seed 0 alone (n=1, marked in the plan-length split)
    and a claim with the flat row is tested on seed 0 only."""
    import shutil

    root, results = tmp_path / "runs", tmp_path / "results"
    for seed in SEEDS:
        _write_seed(root, seed)
    shutil.rmtree(common.run_folder(str(root), "smoke", 1, "flat"))
    assert table1.main(_argv(root, results, 0, 1)) == 0
    assert json.loads((results / "table1_smoke.json").read_text())["seeds"] == [0]
    assert "seed 1: runs not finished, left out" in capsys.readouterr().err
    assert table1.main(_argv(root, results, 0, 1, extra=("--partial-seeds",))) == 0
    assert "seed 1: no finished flat run: its rows left out" in capsys.readouterr().err
    data = json.loads((results / "table1_smoke.json").read_text())
    assert data["table"]["llm"]["test"]["n"] == 2 and data["table"]["flat"]["test"]["n"] == 1
    assert data["table"]["hand"]["test"]["mean"] == (0.38 + 0.36) / 2
    claims = {(c["higher"], c["lower"]): c for c in data["ordering"]["test"]}
    assert claims[("llm", "flat")]["seeds"] == [0] and claims[("hand", "llm")]["seeds"] == [0, 1]
    with pytest.raises(SystemExit):
        table1.main(["--preset", "smoke", "--partial-seeds", "--root", str(root)])
    # The claim's means are over its seeds too, and its line names them.
    flat0 = SEEDS[0]["flat"][0]
    assert claims[("llm", "flat")]["difference"] == pytest.approx(SEEDS[0]["llm"][0] - flat0)
    assert "(+0.040, seed 0)" in (results / "table1_smoke.md").read_text()


def test_stall_trace_takes_the_inventory_after_each_episode_and_tabulates_the_groups():
    """Game 0 made two proposals of three slots: after the first comes the second's view,
    after the second the final inventory; game 1 made one. The table has a column per
    group and a row per kind, with each group's first misses."""
    import stall_trace

    from scope_jax.evaluation.reports import PROPOSAL_KINDS

    before = np.array([[[0, 0], [1, 0], [9, 9]], [[0, 0], [7, 7], [7, 7]]])
    after = stall_trace.counts_after(before, final=[[2, 1], [0, 3]], active=[[1, 1, 0], [1, 0, 0]])
    assert after[0, :2].tolist() == [[1, 0], [2, 1]] and after[1, 0].tolist() == [0, 3]
    group = {"games": 2, "proposals": 5, "first_miss": {k: 1 for k in PROPOSAL_KINDS} | {"none": 0}}
    for kind in stall_trace.KIND_LABELS:
        group |= {kind: 1, f"{kind}_share": 0.2}
    group |= {"within_reach_distance": {1: 2, 3: 1}, "within_reach_no_valid_action": 2}
    data = {"run": "r", "seed": 0, "decomposition": "llm", "plans": [3, 8], "games": 4,
            "subgoal_budget": 10, "employee_steps": 8, "distance_steps": 64,
            "groups": {"lost": group, "won": group},
            "examples": [{"game": 5, "plan_length": 4, "trace": "Final goal: x"}],
            "command": "c", "machine": "m", "wall_s": 60.0}  # fmt: skip
    text = stall_trace.table(data)
    assert "| lost (2 games) | won (2 games) |" in text
    assert "| missed, the planner holds it within one episode | 0.200 (1) | 0.200 (1) |" in text
    assert "| none: every proposal reached | 0 | 0 |" in text and "Final goal: x" in text
    assert "| 1 planner step away | 2 | 2 |" in text and "| 3 planner steps away | 1 | 1 |" in text
    assert "| episode with no valid action | 2 | 2 |" in text


def test_employee_replays_take_the_runs_own_evaluation_key(monkeypatch):
    # employee_rl / employee_budget / cem_data_probe replay the evaluation stage's games
    # with other employees; their rows compare with the stage only on its own key, the
    # run's seed's (employee_budget once always took seed 0's).
    import types

    import employee_budget
    import jax
    import jax.numpy as jnp

    import scope_jax.evaluation.games as games
    import scope_jax.pipeline.setup as setup
    from scope_jax import keys
    from scope_jax.presets import get_preset

    seen, roles = [], []

    def fake_evaluate(models, agent, world, tables, task, key, *args, **kwargs):
        seen.append((agent.employee, np.asarray(jax.random.key_data(key))))
        roles.append((agent.employee, getattr(agent, "manager", None)))
        n = task.goal.shape[0]
        summary = {"success": 0.0, "subgoal_success": 0.0, "invalid_action_rate": 0.0}
        return summary, types.SimpleNamespace(success=jnp.zeros(n, bool))

    monkeypatch.setattr(games, "evaluate_games", fake_evaluate)
    # ADaPT's 200 games as a stand-in task batch: the test needs no file beside the checkout.
    monkeypatch.setattr(games, "adapt_path", lambda which: "adapt.jsonl")
    monkeypatch.setattr(
        games,
        "load_games",
        lambda path, book, world: (
            types.SimpleNamespace(goal=jnp.zeros(200, jnp.int32), commands=None),
            None,
            None,
        ),
    )
    import scope_jax.evaluation.reports as reports

    monkeypatch.setattr(reports, "plan_lengths", lambda world, task: np.full(200, 4))
    monkeypatch.setattr(setup, "rollout_models", lambda config, width: None)
    monkeypatch.setattr(setup, "rollout_width", lambda config, *commands: 0)

    class Agent(types.SimpleNamespace):
        def replace(self, **changes):
            return Agent(**{**vars(self), **changes})

    run = types.SimpleNamespace(budget=get_preset("smoke").budget, config=None, dataset=None,
                                agent=Agent(employee="own"), identity={"seed": 3})  # fmt: skip
    played = common.play_sets(run, {"a": "A", "b": "B"}, 0)
    assert set(played) == {"adapt"} and set(played["adapt"]) == {"a", "b"}
    assert played["adapt"]["a"]["games"] == 200
    rows = employee_budget.play_adapt(run, {"c": (10, "C", None)})
    assert rows["c"]["examples"] == 10 and rows["c"]["solved"] == "0" * 200
    expected = np.asarray(jax.random.key_data(keys.key_for(3, "evaluation", keys.MEASURE)))
    seed0 = np.asarray(jax.random.key_data(keys.key_for(0, "evaluation", keys.MEASURE)))
    assert [employee for employee, _ in seen] == ["A", "B", "C"]
    assert all((key == expected).all() for _, key in seen)
    assert not (expected == seed0).all()
    # Managers in turn over the run's own employee.
    played = common.play_sets(run, {"m": "M"}, 0, role="manager")
    assert roles[-1] == ("own", "M") and set(played["adapt"]) == {"m"}
    with pytest.raises(ValueError, match="role"):
        common.play_sets(run, {"m": "M"}, 0, role="ewm")


def _employee_rl_file(path, seed, imitation, cem, repeats=True, commit="a" * 40):
    """A hand-made `employee_rl.py` result file: its two base rows on the test games."""
    import manager_rl

    def played(solved):
        return {"games": len(solved), "success": solved.count("1") / len(solved),
                "solved": solved}  # fmt: skip

    rows = {"imitation (the run's)": {"sets": {"test": played(imitation)}},
            "run": {"sets": {"test": {**played(cem), "sign_test": manager_rl.sign_test(
                imitation, cem)}}, "heldout_before": 0.9, "heldout_after": 0.8}}  # fmt: skip
    data = {"run": {"preset": "cpu", "seed": seed}, "rows": rows,
            "repeats_evaluation": {"test": repeats}, "provenance": CLEAN,
            "run_made_by": {"commit": commit, "dirty": False}}  # fmt: skip
    path.write_text(json.dumps(data))
    return str(path)


def test_employee_cem_seeds_pools_the_sign_test_and_refuses_untrusted_rows(tmp_path, capsys):
    import employee_cem_seeds

    a = _employee_rl_file(tmp_path / "s0.json", 0, "1100", "1001")  # won 1, lost 1
    b = _employee_rl_file(tmp_path / "s1.json", 1, "111100", "000011")  # won 2, lost 4
    results = tmp_path / "results"
    assert employee_cem_seeds.main([a, b, "--results", str(results), "--tag", "t"]) == 0
    data = json.loads((results / "employee_cem_seeds_cpu_t.json").read_text())
    pooled = data["pooled"]["test"]
    assert (pooled["wins"], pooled["losses"], pooled["seeds"]) == (3, 5, 2)
    assert pooled["p_two_sided"] == pytest.approx(2 * (1 + 8 + 28 + 56) / 256)
    text = (results / "employee_cem_seeds_cpu_t.md").read_text()
    assert "| 1 | test games (6) | 0.667 | 0.333 | -0.333 | 2 / 4, 0.69 | - |" in text
    assert "| pooled (2 seeds) | test games | | | | 3 / 5, 0.73 | |" in text
    assert employee_cem_seeds.by_length(
        {"success_by_plan_length": {"3-4": {"games": 4, "success": 0.5}}},
        {"success_by_plan_length": {"3-4": {"games": 4, "success": 0.75},
                                    "17+": {"games": 0, "success": None}}},
    ) == "3-4: +0.250 (4)"  # fmt: skip
    assert "0.900 -> 0.800" in text and "Runs: all made by commit" in text
    # A `run` row not checked to repeat the evaluation, or runs of two commits: refused.
    c = _employee_rl_file(tmp_path / "s2.json", 2, "10", "01", repeats=None)
    with pytest.raises(SystemExit):
        employee_cem_seeds.main([a, c, "--results", str(results)])
    assert "not checked to repeat the evaluation" in capsys.readouterr().err
    d = _employee_rl_file(tmp_path / "s3.json", 3, "10", "01", commit="b" * 40)
    with pytest.raises(SystemExit):
        employee_cem_seeds.main([a, d, "--results", str(results)])
    assert "refusing to combine runs" in capsys.readouterr().err
    assert employee_cem_seeds.main([a, d, "--results", str(results),
                                    "--allow-mixed-commits"]) == 0  # fmt: skip


def test_manager_budget_links_what_the_manager_needs_and_tests_against_the_imitation(tmp_path):
    import manager_budget

    run = tmp_path / "run"
    for part in ("data", "autoencoder", "latents", "ewm", "employee", "manager", "manager_cem"):
        (run / part).mkdir(parents=True)
    (run / "run.json").write_text('{"preset": "smoke"}')
    out = manager_budget.manager_folder(str(run), 500)
    assert out == str(run) + "-mgr500"
    assert sorted(os.listdir(out)) == ["autoencoder", "data", "latents", "run.json"]

    def played(solved):
        split = {"3-4": {"games": len(solved), "success": solved.count("1") / len(solved)}}
        return {"games": len(solved), "success": solved.count("1") / len(solved),
                "invalid_action_rate": 0.5, "solved": solved,
                "success_by_plan_length": split}  # fmt: skip

    imitation, bigger = manager_budget.IMITATION, "imitation, 500 examples"
    fit = {"heldout_proposals": {"exact_match": 0.75, "token_accuracy": 0.9}}
    managers = {imitation: (100, None, {"heldout_proposals": {"exact_match": 0.5,
                                                              "token_accuracy": 0.8}}),
                bigger: (500, None, fit)}  # fmt: skip
    rows = manager_budget.rows_of(managers, {"test": {imitation: played("0011"),
                                                      bigger: played("1110")}})  # fmt: skip
    assert "sign_test" not in rows[imitation]["sets"]["test"]
    test = rows[bigger]["sets"]["test"]["sign_test"]
    assert (test["wins"], test["losses"]) == (2, 1)  # games 0, 1 won; game 3 lost
    assert rows[bigger]["heldout_exact_match"] == 0.75 and rows[bigger]["examples"] == 500
    data = {"command": "c", "machine": "m", "wall_s": 1.0, "folder": "run",
            "run": {"subgoals": "hand"}, "rows": rows}  # fmt: skip
    text = manager_budget.table(data)
    assert f"| {bigger} | 500 | 0.750 / 0.900 | test (4) | 0.750 | 3-4: 0.750 | 2 / 1, 1 |" in text
