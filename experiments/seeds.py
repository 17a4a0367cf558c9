"""One preset's whole-pipeline runs over seeds, side by side: the agent, the random agent
at the same budget, the split by plan length, and what each RL stage did, per seed and as
mean ± sample std.

    python experiments/seeds.py --preset cpu --seeds 0 1 2

Reads the result files `run_preset.py` writes (`experiments/results/run_<preset>_
<subgoals>_seed<k>.json`, one per seed) and, where the run folder each names is still on
this machine, its per-game outcomes, for the paired test of "the agent beats the random
agent" (`common.paired_bootstrap`).  With `--root`, reads the runs of an experiment root
instead (`<root>/<preset>/seed<k>/<subgoals>/`, as `table1.py` makes them and
`archive_runs.py` keeps them), per-game outcomes included:

    python experiments/seeds.py --preset cpu --seeds 0 1 2 --root experiments/runs/cpu-c3ecbdb \
        --tag c3ecbdb  Refuses to combine runs made by different commits or
by a dirty tree unless `--allow-mixed-commits` (the result then says so).

Writes `experiments/results/seeds_<preset>_<subgoals>[_<tag>].{json,md}`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import common
from common import RESULTS, RefusedError, spread

from scope_jax.evaluation.reports import PLAN_BUCKET_NAMES
from scope_jax.pipeline.run import nested_get as _get

SETS = ("test", "adapt")
PAPER_SCOPE = 0.56  # the paper's SCOPE (Table 1)
TARGET_LIFT = 0.05  # manager RL's held-out lift, per seed
TARGET_MWM_GAP = 0.05  # |MWM - true env| for the imitation manager


def run_file(results: str, preset: str, subgoals: str, seed: int) -> str:
    return os.path.join(results, f"run_{preset}_{subgoals}_seed{seed}.json")


def load_runs(results: str, preset: str, subgoals: str, seeds) -> dict[int, dict]:
    runs, missing = {}, []
    for seed in seeds:
        path = run_file(results, preset, subgoals, seed)
        if not os.path.exists(path):
            missing.append(path)
            continue
        with open(path) as fp:
            runs[seed] = json.load(fp)
    if missing:
        made = "; ".join(f"python experiments/run_preset.py --preset {preset} --subgoals "
                         f"{subgoals} --seed {s}" for s in seeds
                         if run_file(results, preset, subgoals, s) in missing)  # fmt: skip
        raise RefusedError(f"no result file for: {', '.join(missing)} (made by: {made})")
    return _checked_identity(runs, preset, subgoals,
                             lambda seed: run_file(results, preset, subgoals, seed))  # fmt: skip


def _checked_identity(runs: dict[int, dict], preset: str, subgoals: str, where) -> dict:
    """`runs`, once each seed's run is the preset, decomposition and seed asked for
    (`where(seed)` names the file in the refusal)."""
    for seed, data in runs.items():
        run = data["results"]["run"]
        if (run["preset"], run["subgoals"], run["seed"]) != (preset, subgoals, seed):
            raise RefusedError(f"{where(seed)} holds the run {run}, not {preset} / "
                               f"{subgoals} / seed {seed}")  # fmt: skip
    return runs


def load_root_runs(root: str, preset: str, subgoals: str, seeds) -> dict[int, dict]:
    """The runs of an experiment root in the shape of `run_preset.py`'s files: each run
    folder's results.json and timings.json, and the folder itself (its per-game outcomes)."""
    from scope_jax.pipeline.run import RESULTS_FILE, TIMINGS_FILE

    runs, missing = {}, []
    for seed in seeds:
        folder = common.run_folder(root, preset, seed, subgoals)
        path = os.path.join(folder, RESULTS_FILE)
        if not os.path.exists(path):
            missing.append(path)
            continue
        with open(path) as fp:
            results = json.load(fp)
        timings_path = os.path.join(folder, TIMINGS_FILE)
        timings = {}
        if os.path.exists(timings_path):
            with open(timings_path) as fp:
                timings = json.load(fp)
        runs[seed] = {"out": folder, "results": results, "timings": timings}
    if missing:
        raise RefusedError(f"no finished run: {', '.join(missing)}")
    return _checked_identity(runs, preset, subgoals, lambda seed: runs[seed]["out"])


def one_preset(runs: dict[int, dict], allow: bool) -> dict:
    """The preset in full that every run recorded: runs under different budgets are
    refused (unless `allow`, and then the first seed's is returned)."""
    presets = {seed: data["results"]["preset"] for seed, data in runs.items()}
    first = presets[min(presets)]
    differing = sorted(seed for seed, preset in presets.items() if preset != first)
    if differing and not allow:
        raise RefusedError(f"seeds {differing} ran under another preset than seed "
                           f"{min(presets)} (pass {common.MIXED_FLAG} to combine "
                           "them)")  # fmt: skip
    return first


def run_wall_s(timings: dict) -> float:
    """The run's wall time: its stages' (and the dataset's) walls summed, each from the
    call that finished it, so that a resumed run counts every stage once; a timings file
    without per-stage walls gives its call's total."""
    stages = [v for k, v in timings.items() if isinstance(v, float) and k != "total_this_call"]
    return sum(stages) if stages else float(timings.get("total_this_call") or 0.0)


def seed_figures(data: dict) -> dict:
    """The figures of one seed's run that the table reads (None where the run lacks one)."""
    stages = data["results"]["stages"]
    sets = _get(stages, "evaluation", "sets") or {}
    row = {"wall_min": run_wall_s(data.get("timings") or {}) / 60}
    for name in SETS:
        ours, random = sets.get(name, {}), sets.get(name, {}).get("random_agent", {})
        row[name] = {
            "success": ours.get("success"),
            "random_success": random.get("success"),
            "invalid_per_attempt": _get(ours, "report", "invalid", "invalid_per_attempt"),
            "invalid_per_decision": _get(ours, "report", "invalid", "invalid_per_decision"),
            "by_plan_length": {
                length: {
                    "games": _get(ours, "report", "success_by_plan_length", length, "games"),
                    "success": _get(ours, "report", "success_by_plan_length", length, "success"),
                    "random": _get(random, "success_by_plan_length", length, "success"),
                }
                for length in PLAN_BUCKET_NAMES
            },
        }
    manager = stages.get("manager_cem", {})
    before = manager.get("heldout_true_env_before", {})
    after = manager.get("heldout_true_env_after", {})
    row["manager_cem"] = {
        "before": before.get("success"),
        "after": after.get("success"),
        "gain": manager.get("success_gain"),
        "mwm_before": before.get("mwm_success"),
        "mwm_minus_true_env": before.get("mwm_minus_true_env"),
        "sign_test": _sign_test(before.get("solved"), after.get("solved")),
    }
    employee = stages.get("employee_cem", {})
    row["employee_cem"] = {
        "before": _get(employee, "heldout_true_env_before", "subgoal_success"),
        "after": _get(employee, "heldout_true_env_after", "subgoal_success"),
    }
    return row


def _sign_test(before, after):
    import manager_rl

    try:
        return manager_rl.sign_test(before, after)
    except ValueError:  # not the same games
        return None


def beats_random(runs: dict[int, dict], set_name: str) -> dict | None:
    """The paired bootstrap of "the agent's success exceeds the random agent's" on `set_name`,
    pooled over seeds; None when a seed's run folder (its per-game outcomes) is gone."""
    pairs = []
    for seed, data in sorted(runs.items()):
        folder = data.get("out")
        ours = common.read_games(folder, set_name) if folder else None
        solved = _get(data, "results", "stages", "evaluation", "sets", set_name, "random_agent",
                      "solved")  # fmt: skip
        random = common.solved_games(solved, f"seed {seed}'s random agent on {set_name}")
        if ours is None or random is None:
            return None
        pairs.append((ours, random))
    return common.paired_bootstrap(pairs)


def summarise(rows: dict[int, dict]) -> dict:
    """mean ± sample std over the seeds of every figure the table shows."""

    def over(*path):
        values = [_get(row, *path) for row in rows.values()]
        return None if any(v is None for v in values) else spread(values)

    summary = {"wall_min": over("wall_min")}
    for name in SETS:
        summary[name] = {key: over(name, key) for key in ("success", "random_success",
                         "invalid_per_attempt", "invalid_per_decision")}  # fmt: skip
        summary[name]["by_plan_length"] = {
            length: {k: over(name, "by_plan_length", length, k) for k in ("success", "random")}
            for length in PLAN_BUCKET_NAMES
        }
    for stage in ("manager_cem", "employee_cem"):
        keys = [k for k in next(iter(rows.values()))[stage] if k != "sign_test"]
        summary[stage] = {k: over(stage, k) for k in keys}
    return summary


def targets(rows: dict[int, dict], summary: dict) -> list[dict]:
    """The issue's targets, each met or not, from the figures."""
    out = []
    for name in SETS:
        mean = _get(summary, name, "success", "mean")
        out.append({"target": f"SCOPE >= {PAPER_SCOPE} on {name}, mean of the seeds",
                    "measured": mean, "met": mean is not None and mean >= PAPER_SCOPE})  # fmt: skip
    gains = {s: r["manager_cem"]["gain"] for s, r in rows.items()}
    out.append({"target": f"manager CEM lifts held-out success by >= +{TARGET_LIFT} on every seed",
                "measured": gains, "met": all(g is not None and g >= TARGET_LIFT
                                              for g in gains.values())})  # fmt: skip
    gaps = {s: r["manager_cem"]["mwm_minus_true_env"] for s, r in rows.items()}
    out.append({"target": f"MWM within {TARGET_MWM_GAP} of the true env (imitation manager)",
                "measured": gaps, "met": all(g is not None and abs(g) <= TARGET_MWM_GAP
                                             for g in gaps.values())})  # fmt: skip
    return out


def _f(x, fmt="{:.3f}"):
    return "-" if x is None else fmt.format(x)


def _s(entry, fmt="{:.3f}"):
    """'0.420 ± 0.028' (the seeds' n is in the row's label), '0.420' with one seed."""
    if entry is None:
        return "-"
    std = "" if entry["std"] is None else " ± " + fmt.format(entry["std"])
    return fmt.format(entry["mean"]) + std


def table(preset, subgoals, rows, summary, tests, goals, commits, meta) -> str:
    seeds = sorted(rows)
    lines = [f"SCOPE ({subgoals} subgoals), preset `{preset}`, seeds {', '.join(map(str, seeds))}"
             " (each its own whole pipeline run)", "",
             "| seed | test split | random, test | ADaPT 200 | random, ADaPT | manager CEM, "
             "held-out true env (sign test wins / losses, p) | MWM on the same games, before "
             "(minus true env) | employee CEM, held-out Φ0 subgoal success | wall |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for seed in seeds:
        r = rows[seed]
        m, e = r["manager_cem"], r["employee_cem"]
        t = m["sign_test"]
        sign = "-" if t is None else f"{t['wins']} / {t['losses']}, {t['p_two_sided']:.2g}"
        lines.append(
            f"| {seed} | {_f(r['test']['success'])} | {_f(r['test']['random_success'])} | "
            f"{_f(r['adapt']['success'])} | {_f(r['adapt']['random_success'])} | "
            f"{_f(m['before'])} -> {_f(m['after'])} ({_f(m['gain'], '{:+.3f}')}; {sign}) | "
            f"{_f(m['mwm_before'])} ({_f(m['mwm_minus_true_env'], '{:+.3f}')}) | "
            f"{_f(e['before'])} -> {_f(e['after'])} | {r['wall_min']:.1f} min |"
        )
    s = summary
    lines.append(
        f"| mean ± std (n={len(seeds)}) | {_s(s['test']['success'])} | "
        f"{_s(s['test']['random_success'])} | "
        f"{_s(s['adapt']['success'])} | {_s(s['adapt']['random_success'])} | gain "
        f"{_s(s['manager_cem']['gain'])} | gap {_s(s['manager_cem']['mwm_minus_true_env'])} | "
        f"after {_s(s['employee_cem']['after'])} | {_s(s['wall_min'], '{:.1f}')} min |"
    )
    lines += ["", "Success by the planner's plan length (mean ± std over the "
              f"{len(seeds)} seeds), the agent / the random agent at the same budget (games: "
              "over all the seeds; each seed has its own test split):", "",
              "| set | " + " | ".join(PLAN_BUCKET_NAMES) + " |",
              "|---|" + "---|" * len(PLAN_BUCKET_NAMES)]  # fmt: skip
    for name in SETS:
        cells = []
        for length in PLAN_BUCKET_NAMES:
            b = s[name]["by_plan_length"][length]
            games = [rows[k][name]["by_plan_length"][length]["games"] for k in seeds]
            total = "-" if None in games else sum(games)
            cells.append(f"{_s(b['success'])} / {_s(b['random'])} ({total} games)")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "The agent beats the random agent (per set, pooled over the seeds):", ""]
    for name in SETS:
        lines.append(f"- {name}: {common.claim_text(tests[name], 'run folders gone: not tested')}")
    lines += ["", common.bootstrap_description("in mean success, the agent minus the random "
              "agent"), "", "Targets:", "", "| target | measured | met |",
              "|---|---|---|"]  # fmt: skip
    for goal in goals:
        measured = goal["measured"]
        if isinstance(measured, dict):
            measured = ", ".join(f"seed {k}: {_f(v, '{:+.3f}')}" for k, v in measured.items())
        else:
            measured = _f(measured)
        lines.append(f"| {goal['target']} | {measured} | {'yes' if goal['met'] else '**no**'} |")
    lines += ["", "Std is the sample std (ddof = 1) over the seeds, n the number of seeds. "
              "The manager CEM's sign test is exact and two-sided over the held-out games "
              "whose outcome differs. Wall: the run's stages' walls summed, each from the call "
              "that finished it.", "", common.commits_line(commits), "",
              common.provenance_line(meta)]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--subgoals", default="llm")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--results", default=RESULTS, help="where the run files are read and "
                        "the table written (default: experiments/results)")  # fmt: skip
    parser.add_argument(
        "--root",
        default=None,
        help="read the runs of this experiment root "
        "(<root>/<preset>/seed<k>/<subgoals>/) instead of the run files",
    )
    parser.add_argument("--tag", default="", help="suffix of the written file's name")
    common.add_mixed_commits_flag(parser)
    args = parser.parse_args(argv)
    started, began = common.now(), time.perf_counter()
    try:
        if args.root is None:
            runs = load_runs(args.results, args.preset, args.subgoals, args.seeds)
        else:
            runs = load_root_runs(args.root, args.preset, args.subgoals, args.seeds)
        commits = common.check_commits(
            {f"seed {s}": common.made_by(_get(d, "results", "provenance"))
             for s, d in runs.items()}, args.allow_mixed_commits)  # fmt: skip
        preset_full = one_preset(runs, args.allow_mixed_commits)
    except RefusedError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    rows = {seed: seed_figures(data) for seed, data in sorted(runs.items())}
    summary = summarise(rows)
    tests = {name: beats_random(runs, name) for name in SETS}
    goals = targets(rows, summary)
    meta = common.provenance(argv, started, began) | {"preset_full": preset_full}
    data = {**meta, "preset": args.preset, "subgoals": args.subgoals, "seeds": sorted(rows),
            "root": args.root,
            "per_seed": rows, "summary": summary, "beats_random": tests, "targets": goals,
            **commits}  # fmt: skip
    text = table(args.preset, args.subgoals, rows, summary, tests, goals, commits, meta)
    stem = f"seeds_{args.preset}_{args.subgoals}" + (f"_{args.tag}" if args.tag else "")
    common.write_results(stem, data, text, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
