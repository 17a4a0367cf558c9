"""The paper's Fig. 6 as numbers: subgoal and ultimate success as the subgoals lose
explainability (no quantities) and as a proportion p of their item names is remapped.

    python experiments/subgoal_quality.py --preset cpu --seeds 0            # train + table
    python experiments/subgoal_quality.py --preset cpu --seeds 0 --no-train

Variants (one pipeline run each, sharing the seed's dataset, autoencoder and EWM with the
Table 1 runs, `experiments/common.py`): llm (p = 0, with quantities), noqty, remap-0.25,
remap-0.5, remap-1.0.  Output: experiments/results/subgoal_quality_<preset>.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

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


def variant_figures(root: str, preset: str, seed: int, variant: str, train: bool,
                    progress: bool) -> dict | None:  # fmt: skip
    from scope_jax.pipeline.run import RESULTS_FILE

    if train:
        common.variant_run(root, preset, seed, variant, progress=progress)
    path = os.path.join(common.run_folder(root, preset, seed, variant), RESULTS_FILE)
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        stages = json.load(fp)["stages"]
    test = stages["evaluation"]["sets"]["test"]
    employee = stages["employee_cem"]["heldout_true_env_after"]
    return {"test": {k: test[k] for k in FIGURES},
            "employee_subgoal_success_heldout": employee["subgoal_success"]}  # fmt: skip


def tabulate(found: dict[str, dict[int, dict]]) -> dict:
    """{variant: {figure: {mean, std, n}, employee_subgoal_success_heldout}} over seeds."""
    table = {}
    for variant, per_seed in found.items():
        entry = {}
        for figure in FIGURES:
            values = [f["test"][figure] for f in per_seed.values()]
            entry[figure] = {"mean": float(np.mean(values)), "std": float(np.std(values)),
                             "n": len(values)}  # fmt: skip
        values = [f["employee_subgoal_success_heldout"] for f in per_seed.values()]
        entry["employee_subgoal_success_heldout"] = float(np.mean(values))
        table[variant] = entry
    return table


def monotone(table: dict) -> dict:
    """{figure: {points: [[p, mean]], steps: [...], holds, complete}}: whether each figure
    degrades (does not rise) from each remap p to the next, over the measured p.
    `complete` says whether every p of the paper's sweep was measured; `holds` is None
    with fewer than two points."""
    sweep = [(p, v) for v, _, p, _ in VARIANTS if p is not None]
    out = {}
    for figure in FIGURES:
        points = [[p, table[v][figure]["mean"]] for p, v in sweep if v in table]
        steps = [{"from": a[0], "to": b[0], "change": b[1] - a[1], "degrades": b[1] <= a[1]}
                 for a, b in zip(points, points[1:], strict=False)]  # fmt: skip
        out[figure] = {"points": points, "steps": steps,
                       "holds": all(s["degrades"] for s in steps) if steps else None,
                       "complete": len(points) == len(sweep)}  # fmt: skip
    return out


def markdown(table: dict, preset: str, meta: dict) -> str:
    lines = [f"# Subgoal quality (Fig. 6), `{preset}` preset, test split",
             "", "| variant | subgoal success | ultimate success | employee subgoal success, "
             "held-out Φ0 | paper (subgoal, ultimate) |", "|---|---|---|---|---|"]  # fmt: skip
    for variant, label, _, paper in VARIANTS:
        paper = ", ".join("-" if v is None else str(v) for v in paper)
        if variant not in table:
            lines.append(f"| {label} | not run | not run | not run | {paper} |")
            continue
        e = table[variant]

        def cell(figure: str, e=e) -> str:
            std = f" ± {e[figure]['std']:.3f}" if e[figure]["n"] > 1 else ""
            return f"{e[figure]['mean']:.3f}{std} (n={e[figure]['n']})"

        lines.append(f"| {label} | {cell('subgoal_success')} | {cell('success')} | "
                     f"{e['employee_subgoal_success_heldout']:.3f} | {paper} |")  # fmt: skip
    lines += ["", "Does success degrade monotonically with p (on our means)?", ""]
    for figure, check in monotone(table).items():
        points = ", ".join(f"p={p:g}: {m:.3f}" for p, m in check["points"])
        verdict = {None: "not measured (fewer than two p)", True: "yes",
                   False: "no"}[check["holds"]]  # fmt: skip
        missing = "" if check["complete"] else " (not every p measured)"
        lines.append(f"- {figure.replace('_', ' ')}: {verdict}{missing}; {points}")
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
    args = parser.parse_args(argv)
    began, started = time.perf_counter(), common.now()
    common.enable_compilation_cache(args.root)
    found: dict[str, dict[int, dict]] = {}
    for variant in args.variants:
        for seed in args.seeds:
            figures = variant_figures(args.root, args.preset, seed, variant, not args.no_train,
                                      not args.quiet)  # fmt: skip
            if figures is not None:
                found.setdefault(variant, {})[seed] = figures
    if not found:
        print("no variant has a finished run: nothing to tabulate", file=sys.stderr)
        return 1
    table = tabulate(found)
    meta = common.provenance(argv, started, began)
    data = {"preset": args.preset, "table": table, "per_seed": found,
            "remap_p": {v: p for v, _, p, _ in VARIANTS}, "monotone": monotone(table),
            "paper": {v: paper for v, _, _, paper in VARIANTS}, **meta}  # fmt: skip
    common.write_results(f"subgoal_quality_{args.preset}", data,
                         markdown(table, args.preset, meta), args.results)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
