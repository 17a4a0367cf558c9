"""Does the presets' employee CEM lift the whole agent? `employee_rl.py`'s two base rows
(the run's imitation employee and its own employee after CEM, each under the run's manager
after CEM, on the evaluation stage's key) gathered over seeds, with one sign test per seed
and set and one over the seeds pooled.

    python experiments/employee_cem_seeds.py \\
        experiments/results/employee_rl_cpu_seed0_recovery.json \\
        experiments/results/employee_rl_cpu_seed1_c3ecbdb.json \\
        experiments/results/employee_rl_cpu_seed2_c3ecbdb.json --tag c3ecbdb

Each input is an `employee_rl.py` result file of one seed's run; its `run` row must repeat
that run's evaluation game for game (the file records the check) and the runs must come
from one commit (`--allow-mixed-commits` overrides). The pooled test adds up, over the
seeds, the games the CEM employee wins and loses against the imitation employee: under the
null each differing game goes either way with probability 1/2, whichever seed it is from
(the test split is each seed's own; ADaPT's 200 games are the same games, played by
another agent per seed).

Writes `experiments/results/employee_cem_seeds_<preset>[_<tag>].{json,md}`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

IMITATION, CEM = "imitation (the run's)", "run"
SETS = {"test": "test games", "adapt": "ADaPT 200"}


def read_seed(path: str) -> dict:
    """One `employee_rl.py` file's base rows: {seed, preset, run, made_by, sets, figures}.
    Raises `RefusedError` naming the file when its rows cannot be used."""
    with open(path) as fp:
        data = json.load(fp)
    rows = data.get("rows", {})
    missing = [name for name in (IMITATION, CEM) if name not in rows]
    if missing:
        raise common.RefusedError(f"{path}: no {' or '.join(map(repr, missing))} row")
    repeats = data.get("repeats_evaluation", {})
    for set_name in rows[CEM]["sets"]:
        if repeats.get(set_name) is not True:
            raise common.RefusedError(
                f"{path}: its `run` row is not checked to repeat the evaluation on "
                f"{set_name!r} ({repeats.get(set_name)!r}): the rows would not be the run's"
            )
    identity = data["run"]
    return {
        "path": path,
        "seed": identity["seed"],
        "preset": identity["preset"],
        "run_made_by": run_commit(path, data),
        "tabulated_by": common.made_by(data.get("provenance")),
        "heldout": {k: rows[CEM].get(k) for k in ("heldout_before", "heldout_after")},
        "recovery": {name: rows[name].get("recovery_success") for name in (IMITATION, CEM)},
        "sets": {
            s: {name: rows[name]["sets"][s] for name in (IMITATION, CEM)} for s in rows[CEM]["sets"]
        },
    }


def run_commit(path: str, data: dict) -> dict:
    """{commit, dirty} of the pipeline run a file's rows come from: as the file records it
    (`employee_rl.py` since it records `run_made_by`), else read from the run folder its
    command names, where that folder is still on this machine."""
    import shlex

    if data.get("run_made_by"):
        return data["run_made_by"]
    words = shlex.split(data.get("command", ""))
    folder = words[words.index("--run") + 1] if "--run" in words[:-1] else None
    if folder is None or not os.path.isdir(folder):
        raise common.RefusedError(f"{path}: it does not record which commit made its run, "
                                  f"and its run folder {folder!r} is not here to read")  # fmt: skip
    return common.run_made_by(folder)


def pooled(per_seed: list[dict], set_name: str) -> dict | None:
    from manager_rl import sign_test_of_counts

    tests = [s["sets"][set_name][CEM]["sign_test"] for s in per_seed if set_name in s["sets"]]
    if not tests:
        return None
    wins, losses = sum(t["wins"] for t in tests), sum(t["losses"] for t in tests)
    return {**sign_test_of_counts(wins, losses), "seeds": len(tests)}


def by_length(imitation: dict, cem: dict) -> str:
    """CEM minus imitation success in each planner-plan-length bin (games in brackets)."""
    a, b = imitation.get("success_by_plan_length"), cem.get("success_by_plan_length")
    if not a or not b:
        return "-"
    from scope_jax.evaluation.reports import PLAN_BUCKET_NAMES

    cells = []
    for name, after in sorted(
        b.items(), key=lambda kv: (PLAN_BUCKET_NAMES + (kv[0],)).index(kv[0])
    ):
        before = a.get(name)
        if after.get("success") is None or not before or before.get("success") is None:
            continue
        cells.append(f"{name}: {after['success'] - before['success']:+.3f} ({after['games']})")
    return ", ".join(cells) or "-"


def table(per_seed: list[dict], pools: dict, preset: str, commits: dict) -> str:
    from manager_rl import sign_test_cell

    lines = [
        f"The presets' employee CEM against the imitation employee, `{preset}` preset, each "
        "under its run's manager after CEM (the evaluation stage's key and acting options)",
        "",
        "| seed | set | imitation employee | employee after CEM | difference | sign test, CEM vs "
        "imitation: won / lost, p | difference by planner-plan length |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in per_seed:
        for set_name, by in s["sets"].items():
            a, b = by[IMITATION]["success"], by[CEM]["success"]
            lines.append(f"| {s['seed']} | {SETS.get(set_name, set_name)} ({by[CEM]['games']}) "
                         f"| {a:.3f} | {b:.3f} | {b - a:+.3f} | "
                         f"{sign_test_cell(by[CEM]['sign_test'])} | "
                         f"{by_length(by[IMITATION], by[CEM])} |")  # fmt: skip
    for set_name, test in pools.items():
        if test is not None:
            lines.append(f"| pooled ({test['seeds']} seeds) | {SETS.get(set_name, set_name)} "
                         f"| | | | {sign_test_cell(test)} | |")  # fmt: skip
    lines += [
        "",
        "The employee's own measures (greedy, true env): held-out Φ0 subgoal success before "
        "-> after its CEM, and from the held-out states where the imitation employee misses "
        "a subgoal (`employee_rl.py --recovery-games`):",
        "",
        "| seed | held-out Φ0, before -> after | held-out stuck states: imitation / after CEM |",
        "|---|---|---|",
    ]

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    for s in per_seed:
        h, r = s["heldout"], s["recovery"]
        lines.append(f"| {s['seed']} | {f(h['heldout_before'])} -> {f(h['heldout_after'])} | "
                     f"{f(r[IMITATION])} / {f(r[CEM])} |")  # fmt: skip
    lines += [
        "",
        "The sign test is exact and two-sided over the games whose outcome differs; pooled: "
        "the seeds' differing games added up. " + common.commits_line(commits) + " Inputs: "
        + ", ".join(f"`{os.path.relpath(s['path'], os.path.dirname(common.HERE))}`"
                    for s in per_seed) + ".",
    ]  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", help="employee_rl.py result files, one per seed")
    parser.add_argument("--tag", default="", help="appended to the result files' name")
    parser.add_argument("--results", default=common.RESULTS)
    common.add_mixed_commits_flag(parser)
    args = parser.parse_args(argv)
    started, began = common.now(), time.perf_counter()
    try:
        per_seed = sorted((read_seed(p) for p in args.files), key=lambda s: s["seed"])
        seeds = [s["seed"] for s in per_seed]
        if len(set(seeds)) != len(seeds):
            raise common.RefusedError(f"two files of one seed: seeds {seeds}")
        presets = {s["preset"] for s in per_seed}
        if len(presets) != 1:
            raise common.RefusedError(f"runs of several presets: {sorted(presets)}")
        # The runs must be one commit's; the files' own code may differ (it only replays).
        made = {s["path"]: s["run_made_by"] for s in per_seed}
        commits = common.check_commits(made, args.allow_mixed_commits)
    except common.RefusedError as error:
        parser.error(str(error))
    preset = presets.pop()
    pools = {name: pooled(per_seed, name) for name in SETS}
    data = {**common.provenance(argv, started, began, preset), "seeds": per_seed,
            "pooled": pools, "commits": commits}  # fmt: skip
    stem = f"employee_cem_seeds_{preset}" + (f"_{args.tag}" if args.tag else "")
    text = table(per_seed, pools, preset, commits) + "\n\n" + common.provenance_line(data)
    common.write_results(stem, data, text, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
