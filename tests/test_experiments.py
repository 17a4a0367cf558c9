"""The experiment scripts' own logic: tabulating finished runs, the ordering and monotonicity
checks the issue asks to be measured, and the figures, on hand-made run folders (no
training: the pipeline and the baseline rows have their own tests)."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "experiments"))

import common  # noqa: E402
import figures  # noqa: E402
import manager_rl  # noqa: E402
import subgoal_quality  # noqa: E402
import table1  # noqa: E402

from scope_jax.pipeline.run import RESULTS_FILE  # noqa: E402


@pytest.fixture(autouse=True)
def no_cache_switch(monkeypatch):
    # The scripts point JAX's compilation cache at their root; the suite keeps its own.
    monkeypatch.setattr(common, "enable_compilation_cache", lambda root: None)


def _sets(test, adapt, subgoal=0.5):
    return {"test": {"success": test, "subgoal_success": subgoal},
            "adapt": {"success": adapt, "subgoal_success": subgoal}}  # fmt: skip


def _write_run(root, seed, variant, sets, employee_subgoal=0.7):
    folder = common.run_folder(str(root), "smoke", seed, variant)
    os.makedirs(folder)
    stages = {
        "evaluation": {"sets": sets},
        "employee_cem": {"heldout_true_env_after": {"subgoal_success": employee_subgoal}},
    }
    with open(os.path.join(folder, RESULTS_FILE), "w") as fp:
        json.dump({"stages": stages}, fp)


# Made-up success rates, chosen so that each of the paper's claims is decided differently.
SEEDS = {  # seed: {row: (test, adapt)}
    0: {"llm": (0.40, 0.50), "hand": (0.38, 0.42), "flat": (0.36, 0.39),
        "no-manager-rl": (0.42, 0.40), "oracle": (1.0, 1.0), "random": (0.35, 0.2)},
    1: {"llm": (0.44, 0.52), "hand": (0.36, 0.46), "flat": (0.30, 0.41),
        "no-manager-rl": (0.40, 0.38), "oracle": (1.0, 1.0), "random": (0.33, 0.2)},
}  # fmt: skip


def _write_seed(root, seed):
    rows = SEEDS[seed]
    for variant in table1.TRAINED:
        _write_run(root, seed, variant, _sets(*rows[variant]))
    baseline = {k: _sets(*rows[k]) for k in ("no-manager-rl", "oracle", "random")}
    path = os.path.join(str(root), "smoke", f"seed{seed}", "baseline_rows.json")
    with open(path, "w") as fp:
        json.dump(baseline | {"seconds": 1.0}, fp)


def test_table1_tabulates_finished_seeds_and_checks_the_papers_ordering(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "results"
    for seed in SEEDS:
        _write_seed(root, seed)
    os.makedirs(common.run_folder(str(root), "smoke", 2, "llm"))  # seed 2: unfinished
    argv = ["--preset", "smoke", "--seeds", "0", "1", "2", "--no-train", "--root", str(root),
            "--results", str(results), "--quiet"]  # fmt: skip
    assert table1.main(argv) == 0
    data = json.loads((results / "table1_smoke.json").read_text())
    assert data["seeds"] == [0, 1]
    llm = data["table"]["llm"]["test"]
    assert llm["n"] == 2 and llm["values"] == [0.40, 0.44]
    assert llm["mean"] == pytest.approx(0.42) and llm["std"] == pytest.approx(0.02)
    assert data["table"]["oracle"]["adapt"]["mean"] == 1.0
    claims = {(c["higher"], c["lower"]): c for c in data["ordering"]["test"]}
    # hand >= llm: 0.37 vs 0.42, fails; llm > flat: +0.09, beyond the spread (0.03)
    assert not claims[("hand", "llm")]["holds"]
    assert claims[("llm", "flat")]["holds"] and claims[("llm", "flat")]["beyond_spread"]
    # flat > no-manager-rl: 0.33 vs 0.41 fails
    assert not claims[("flat", "no-manager-rl")]["holds"]
    assert claims[("flat", "no-manager-rl")]["difference"] == pytest.approx(-0.08)
    table = (results / "table1_smoke.md").read_text()
    assert "| SCOPE (LLM subgoals) | 0.420 ± 0.020 (n=2) | 0.510 ± 0.010 (n=2) | 0.56 |" in table
    assert "hand ≥ LLM: does not hold (-0.050" in table


def test_table1_with_one_seed_has_no_spread_and_with_none_writes_nothing(tmp_path, capsys):
    root, results = tmp_path / "runs", tmp_path / "results"
    argv = ["--preset", "smoke", "--seeds", "0", "--no-train", "--root", str(root),
            "--results", str(results), "--quiet"]  # fmt: skip
    assert table1.main(argv) == 1
    assert "nothing to tabulate" in capsys.readouterr().err
    assert not results.exists()
    _write_seed(root, 0)
    assert table1.main(argv) == 0
    data = json.loads((results / "table1_smoke.json").read_text())
    assert {c["beyond_spread"] for c in data["ordering"]["adapt"]} == {None}
    assert "(n=1)" in (results / "table1_smoke.md").read_text()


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

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = figures.fig6("smoke", plt, str(results))
    assert path == str(results / "fig6_subgoal_quality_smoke.png")
    image = plt.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and np.ptp(image) > 0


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
    # before: 0.3 on both seeds; after: 0.35 and 0.45 (mean 0.40, std 0.05); hand has no run
    mean, std = drawn["llm"]
    assert mean == pytest.approx([0.3, 0.4]) and std == pytest.approx([0.0, 0.05])
    assert path == str(results / "fig4_manager_rl_smoke.png")
    assert np.ptp(plt.imread(path)) > 0


def test_table1_reads_the_ppo_rows_of_ppo_flat(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "results"
    _write_seed(root, 0)
    os.makedirs(results)
    variants = {v: {"per_seed": {"0": _sets(t, a)}} for v, (t, a) in
                (("plain", (0.01, 0.02)), ("masked", (0.11, 0.12)))}  # fmt: skip
    (results / "ppo_flat_smoke.json").write_text(json.dumps({"variants": variants}))
    argv = ["--preset", "smoke", "--seeds", "0", "--no-train", "--root", str(root),
            "--results", str(results), "--quiet"]  # fmt: skip
    assert table1.main(argv) == 0
    table = (results / "table1_smoke.md").read_text()
    assert "| flat PPO (rejax), no action mask | 0.010 (n=1) | 0.020 (n=1) | - |" in table
    assert "| flat PPO (rejax), with the action mask | 0.110 (n=1) | 0.120 (n=1) | - |" in table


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
