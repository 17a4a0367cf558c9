"""How the finished agent acts, varied on one run: only the `evaluation` stage redone, with
other acting options (`pipeline.budget.acting`), every trained stage shared.

    python experiments/acting.py --run runs/cpu-llm-seed0 --variants resample-repeats

Each variant is a run folder `<run>-act-<variant>` whose trained stages are links to the
base run's, so the same agent plays the same games with the same keys and only the
option differs; rows are paired game by game with the base run's own evaluation (exact
two-sided sign test over the games whose outcome differs).

Writes `experiments/results/acting_<preset>_seed<k>[_<tag>].{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import common

SETS = ("test", "adapt")

# Each variant: (what it tests, changes to the run's Budget).
VARIANTS = {
    "resample-repeats": ("a proposal that repeats the subgoal the last episode failed on, "
                         "with the inventory unchanged, is redrawn (the greedy manager, "
                         "shown the same view, otherwise proposes it to the end of the "
                         "budget)", {"resample_repeats": True}),
    "no-resample": ("the manager's proposals are never redrawn (not even unparseable or "
                    "already-held ones)", {"resample_proposals": False}),
}  # fmt: skip


def variant_budget(budget, variant: str):
    return dataclasses.replace(budget, **VARIANTS[variant][1])


def variant_folder(base: str, variant: str) -> str:
    """`<base>-act-<variant>`: links to every stage of `base` but the evaluation."""
    from scope_jax.pipeline.stages import STAGES

    parts = [p for p in ("data", *STAGES) if p != "evaluation"]
    return common.linked_folder(base, f"act-{variant}", parts)


def set_figures(folder: str) -> dict:
    """Per set: success, the proposal and invalid-action report, plan-length split, and
    per-game outcomes, from a finished evaluation stage."""
    with open(os.path.join(folder, "evaluation", "result.json")) as fp:
        sets = json.load(fp)["metrics"]["sets"]
    out = {}
    for name in SETS:
        if name not in sets:
            continue
        s, games = sets[name], common.read_games(folder, name)
        report = s.get("report", {})
        out[name] = {
            "success": s["success"],
            "random_success": s.get("random_agent", {}).get("success"),
            "subgoals_per_game": s.get("subgoals_per_game"),
            "invalid_per_decision": report.get("invalid", {}).get("invalid_per_decision"),
            "repeated_share": report.get("proposals", {}).get("repeated_share"),
            "by_plan_length": {
                k: v.get("success")
                for k, v in report.get("success_by_plan_length", {}).items()
                if v.get("games")
            },  # fmt: skip
            "solved": None if games is None else "".join("1" if x else "0" for x in games.success),
        }
    return out


def _f(x, fmt="{:.3f}"):
    return "-" if x is None else fmt.format(x)


def table(rows: dict, base: str) -> str:
    lines = [f"Acting variants on `{base}` (only `evaluation` redone: the same agent, games "
             "and keys)", "",
             "| variant | set | success (random agent) | sign test vs base: wins / losses, p "
             "| subgoals per game | invalid per decision | repeated proposals | by plan "
             "length |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for variant, row in rows.items():
        for name, s in row["sets"].items():
            t = s.get("sign_test")
            sign = "-" if t is None else f"{t['wins']} / {t['losses']}, {t['p_two_sided']:.2g}"
            lengths = ", ".join(f"{k}: {_f(v)}" for k, v in s["by_plan_length"].items())
            lines.append(
                f"| {variant} | {name} | {_f(s['success'])} "
                f"({_f(s['random_success'])}) | {sign} | {_f(s['subgoals_per_game'], '{:.2f}')} "
                f"| {_f(s['invalid_per_decision'])} | {_f(s['repeated_share'])} | {lengths} |"
            )
    lines += [""] + [f"- {variant}: {row['about']}" for variant, row in rows.items()]
    lines += ["", "Greedy manager and employee in the true env; the sign test is exact and "
              "two-sided over the games whose outcome differs from the base run's."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_variant_arguments(parser, VARIANTS, "a finished `scope-jax run` folder")
    args = parser.parse_args(argv)
    import manager_rl

    from scope_jax.data.storage import load_dataset
    from scope_jax.pipeline.run import read_run, run_budget
    from scope_jax.pipeline.stages import run_stages
    from scope_jax.presets import get_preset

    started, began = common.now(), time.perf_counter()
    run = read_run(args.run)
    if run is None or not os.path.exists(os.path.join(args.run, "evaluation", "result.json")):
        parser.error(f"{args.run} holds no run with a finished evaluation stage")
    spec = get_preset(run["preset"])
    budget = run_budget(run["preset"], run["subgoals"])
    dataset = load_dataset(os.path.join(args.run, "data"))
    rows = {"base": {"about": "the base run's own evaluation", "sets": set_figures(args.run)}}
    for variant in args.variants:
        out = variant_folder(args.run, variant)
        t0 = time.perf_counter()
        run_stages(spec.models, dataset, out, run["seed"], variant_budget(budget, variant),
                   ("evaluation",), progress=not args.quiet)  # fmt: skip
        sets = set_figures(out)
        for name, s in sets.items():
            s["sign_test"] = manager_rl.sign_test(rows["base"]["sets"][name]["solved"],
                                                  s["solved"])  # fmt: skip
        rows[variant] = {"about": VARIANTS[variant][0], "sets": sets,
                         "this_call_s": time.perf_counter() - t0}  # fmt: skip
        print(table(rows, args.run), flush=True)
    meta = common.provenance(argv, started, began, run["preset"])
    data = {**meta, "run": run, "base_folder": args.run, "variants": rows}
    stem = f"acting_{run['preset']}_seed{run['seed']}" + (f"_{args.tag}" if args.tag else "")
    text = table(rows, args.run) + "\n" + common.provenance_line(meta) + "\n"
    common.write_results(stem, data, text, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
