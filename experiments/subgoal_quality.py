"""The paper's Fig. 6 as numbers: subgoal and ultimate success as the subgoals lose
explainability (no quantities) and as a proportion p of their item names is remapped.

    python experiments/subgoal_quality.py --preset cpu --seeds 0            # train + table
    python experiments/subgoal_quality.py --preset cpu --seeds 0 --no-train

Variants (one pipeline run each, sharing the seed's dataset, autoencoder and EWM with the
Table 1 runs, `experiments/common.py`): llm (p = 0, with quantities), noqty, remap-0.25,
remap-0.5, remap-1.0.  Mean +- sample std over the seeds (no std with one seed).  Each
step of the remap sweep is judged by a paired bootstrap over the test split's games
(`common.paired_bootstrap`): does the figure fall from one p to the next?  So is the
paper's claim that subgoals without quantities lower it (llm against noqty).  The runs combined
must be one commit on a clean tree (`--allow-mixed-commits` overrides).  Output:
experiments/results/subgoal_quality_<preset>.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import NamedTuple

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

VARIANTS = (  # (variant, label, remap p, paper (subgoal, ultimate) where the paper says)
    ("llm", "LLM subgoals (p = 0)", 0.0, (None, 0.56)),
    ("noqty", "no quantities", None, (None, None)),
    ("remap-0.25", "remapped p = 0.25", 0.25, (0.29, 0.09)),
    ("remap-0.5", "remapped p = 0.5", 0.5, (None, None)),
    ("remap-1.0", "remapped p = 1.0", 1.0, (0.05, 0.02)),
)
FIGURES = ("success", "subgoal_success")


class VariantRun(NamedTuple):
    figures: dict  # {"test": {figure: value}, "employee_subgoal_success_heldout": value}
    made_by: dict  # {commit, dirty} of the run
    games: object  # common.Games on the test split, or None where not recorded


def variant_figures(root: str, preset: str, seed: int, variant: str, train: bool,
                    progress: bool) -> VariantRun | None:  # fmt: skip
    from scope_jax.pipeline.run import RESULTS_FILE

    if train:
        common.variant_run(root, preset, seed, variant, progress=progress)
    folder = common.run_folder(root, preset, seed, variant)
    path = os.path.join(folder, RESULTS_FILE)
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        summary = json.load(fp)
    stages = summary["stages"]
    test = stages["evaluation"]["sets"]["test"]
    employee = stages["employee_cem"]["heldout_true_env_after"]
    figures = {"test": {k: test[k] for k in FIGURES},
               "employee_subgoal_success_heldout": employee["subgoal_success"]}  # fmt: skip
    return VariantRun(figures, common.made_by(summary.get("provenance")),
                      common.read_games(folder, "test"))  # fmt: skip


def tabulate(found: dict[str, dict[int, dict]]) -> dict:
    """{variant: {figure: {mean, std, n, values, seeds}, employee_subgoal_success_heldout}}
    over seeds; std the sample std, None with one seed."""
    table = {}
    for variant, per_seed in found.items():
        entry = {}
        for figure in FIGURES:
            values = [f["test"][figure] for f in per_seed.values()]
            entry[figure] = common.spread(values) | {"seeds": list(per_seed)}
        values = [f["employee_subgoal_success_heldout"] for f in per_seed.values()]
        entry["employee_subgoal_success_heldout"] = common.spread(values)["mean"]
        table[variant] = entry
    return table


def paired_step(table: dict, games: dict, a: str, b: str, figure: str):
    """(b's mean minus a's, the paired bootstrap that a's figure exceeds b's on the seeds
    both have or None, why it is None or None): one comparison of two variants."""
    change = table[b][figure]["mean"] - table[a][figure]["mean"]
    seeds = sorted(set(table[a][figure].get("seeds", ()))
                   & set(table[b][figure].get("seeds", ())))  # fmt: skip
    missing = [f"{v} (seed {s})" for s in seeds for v in (a, b)
               if games.get(v, {}).get(s) is None]  # fmt: skip
    test = None
    if seeds and not missing:
        test = common.paired_bootstrap([(games[a][s], games[b][s]) for s in seeds], figure)
    untested = None
    if test is None:
        why = ", ".join(missing) or "no seed has both runs"
        untested = f"no per-game outcomes: not tested ({why})"
    return change, test, untested


def no_quantity_claim(table: dict, games: dict | None = None) -> dict | None:
    """The paper's Fig. 6a claim that subgoals without quantities (less explainable) lower
    success: {figure: {change (noqty minus llm), lower, test, untested}}, the test the
    paired bootstrap that the llm row's figure exceeds the noqty row's; None unless both
    rows were run."""
    if "llm" not in table or "noqty" not in table:
        return None
    out = {}
    for figure in FIGURES:
        change, test, untested = paired_step(table, games or {}, "llm", "noqty", figure)
        out[figure] = {"change": change, "lower": change < 0, "test": test,
                       "untested": untested}  # fmt: skip
    return out


def monotone(table: dict, games: dict[str, dict[int, object]] | None = None) -> dict:
    """{figure: {points: [[p, mean]], steps: [...], holds, complete}}: whether each figure
    degrades (does not rise) from each remap p to the next, over the measured p.
    `complete` says whether every p of the paper's sweep was measured; `holds` is None
    with fewer than two points.  Each step's `test` is the paired bootstrap that the
    figure at the lower p exceeds the one at the next (`common.paired_bootstrap`, on the
    test split's per-game outcomes `games` ({variant: {seed: Games}}) of the seeds both
    have), None (`untested` says why) where a run lacks them."""
    games = games or {}
    sweep = [(p, v) for v, _, p, _ in VARIANTS if p is not None]
    out = {}
    for figure in FIGURES:
        measured = [(p, v) for p, v in sweep if v in table]
        points = [[p, table[v][figure]["mean"]] for p, v in measured]
        steps = []
        for (p, a), (q, b) in zip(measured, measured[1:], strict=False):
            change, test, untested = paired_step(table, games, a, b, figure)
            steps.append({"from": p, "to": q, "change": change, "degrades": change <= 0,
                          "test": test, "untested": untested})  # fmt: skip
        out[figure] = {"points": points, "steps": steps,
                       "holds": all(s["degrades"] for s in steps) if steps else None,
                       "complete": len(points) == len(sweep)}  # fmt: skip
    return out


def markdown(table: dict, preset: str, meta: dict, check: dict | None = None,
             runs: dict | None = None, noqty: dict | None = None) -> str:  # fmt: skip
    lines = [f"# Subgoal quality (Fig. 6), `{preset}` preset, test split",
             "", "Mean ± sample std (ddof=1) over the seeds, n seeds; no std with one seed.",
             "", "| variant | subgoal success | ultimate success | employee subgoal success, "
             "held-out Φ0 | paper (subgoal, ultimate) |", "|---|---|---|---|---|"]  # fmt: skip
    for variant, label, _, paper in VARIANTS:
        paper = ", ".join("-" if v is None else str(v) for v in paper)
        if variant not in table:
            lines.append(f"| {label} | not run | not run | not run | {paper} |")
            continue
        e = table[variant]
        lines.append(f"| {label} | {common.spread_text(e['subgoal_success'])} | "
                     f"{common.spread_text(e['success'])} | "
                     f"{e['employee_subgoal_success_heldout']:.3f} | {paper} |")  # fmt: skip
    if "noqty" in table:
        lines += ["", "The no-quantities row's subgoal figures are measured against its own "
                  "subgoals, which name no counts: one is reached once each item it names is "
                  "held at all, so its subgoal columns do not compare with the other rows'; "
                  "its ultimate success does."]  # fmt: skip
    lines += ["", "Does success degrade monotonically with p (on our means; each step by the "
                  "test below)?", ""]  # fmt: skip
    for figure, found in (monotone(table) if check is None else check).items():
        points = ", ".join(f"p={p:g}: {m:.3f}" for p, m in found["points"])
        verdict = {None: "not measured (fewer than two p)", True: "yes",
                   False: "no"}[found["holds"]]  # fmt: skip
        missing = "" if found["complete"] else " (not every p measured)"
        lines.append(f"- {figure.replace('_', ' ')}: {verdict}{missing}; {points}")
        for step in found["steps"]:
            test = common.claim_text(step["test"], step["untested"] or "not tested")
            lines.append(f"  - p={step['from']:g} → {step['to']:g}: {step['change']:+.3f} on the "
                         f"means; bootstrap that it falls (p={step['from']:g} minus "
                         f"p={step['to']:g}): {test}")  # fmt: skip
    lines += ["", "Do subgoals without quantities lower success (the paper's Fig. 6a: less "
                  "explainable subgoals, lower ultimate success)?", ""]  # fmt: skip
    claim = no_quantity_claim(table) if noqty is None else noqty
    if claim is None:
        lines.append("- not measured (the llm and noqty rows are both needed)")
    for figure, found in (claim or {}).items():
        test = common.claim_text(found["test"], found["untested"] or "not tested")
        lines.append(f"- {figure.replace('_', ' ')}: llm {table['llm'][figure]['mean']:.3f}, "
                     f"noqty {table['noqty'][figure]['mean']:.3f}: {found['change']:+.3f} on "
                     f"the means; bootstrap that it falls (llm minus noqty): {test}"
                     + ("; subgoals of another kind (above): not the paper's claim"
                        if figure == "subgoal_success" else ""))  # fmt: skip
    compared = ("in the figure pooled over the games (ultimate success: solved over games; "
                "subgoal success: subgoals reached over subgoals proposed), at one p minus at "
                "the next (or the llm row minus the noqty row)")  # fmt: skip
    lines += ["", common.bootstrap_description(compared)]
    if runs is not None:
        lines += ["", common.commits_line(runs)]
    lines += ["", common.provenance_line(meta)]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=("smoke", "quick", "cpu", "paper"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--variants", nargs="+", default=[v for v, *_ in VARIANTS],
                        choices=[v for v, *_ in VARIANTS])  # fmt: skip
    parser.add_argument("--root", default=common.DEFAULT_ROOT)
    parser.add_argument("--results", default=common.RESULTS, help="where the table goes")
    parser.add_argument("--no-train", action="store_true", help="tabulate finished runs only")
    parser.add_argument("--quiet", action="store_true")
    common.add_mixed_commits_flag(parser)
    args = parser.parse_args(argv)
    began, started = time.perf_counter(), common.now()
    common.enable_compilation_cache(args.root)
    found: dict[str, dict[int, dict]] = {}
    made, games = {}, {}
    for variant in args.variants:
        for seed in args.seeds:
            run = variant_figures(args.root, args.preset, seed, variant, not args.no_train,
                                  not args.quiet)  # fmt: skip
            if run is not None:
                found.setdefault(variant, {})[seed] = run.figures
                made[common.run_folder(args.root, args.preset, seed, variant)] = run.made_by
                games.setdefault(variant, {})[seed] = run.games
    if not found:
        print("no variant has a finished run: nothing to tabulate", file=sys.stderr)
        return 1
    table = tabulate(found)
    try:
        runs = common.check_commits(made, args.allow_mixed_commits)
        check = monotone(table, games)
        noqty = no_quantity_claim(table, games)
    except common.RefusedError as error:
        print(f"subgoal_quality: {error}", file=sys.stderr)
        return 2
    meta = common.provenance(argv, started, began, args.preset)
    data = {"preset": args.preset, "table": table, "per_seed": found,
            "remap_p": {v: p for v, _, p, _ in VARIANTS}, "monotone": check,
            "no_quantities": noqty,
            "paper": {v: paper for v, _, _, paper in VARIANTS}, **runs, **meta}  # fmt: skip
    text = markdown(table, args.preset, meta, check, runs, noqty)
    common.write_results(f"subgoal_quality_{args.preset}", data, text, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
