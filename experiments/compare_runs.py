"""Two finished pipeline runs on the same games: did B solve more than A, and is it more
than chance?

    python experiments/compare_runs.py --a runs/cpu-old --b runs/cpu-new --set adapt

For a set both runs played (`adapt`: ADaPT's 200, the same games for every run; `test`:
the generated split, the same games only for runs of one dataset), each run's success,
the exact two-sided sign test over the games whose outcome differs, and the paired
bootstrap over games of "B's success exceeds A's" (`common.paired_bootstrap`). Refused
(exit 2) when the two files are not outcomes on the same games in the same order.

Output: experiments/results/compare_<name>.{json,md} (`--name`, default `<set>`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402
import manager_rl  # noqa: E402


def run_record(folder: str) -> dict:
    """What made a run: its `results.json` provenance (commit, tree) and preset."""
    from scope_jax.pipeline.run import RESULTS_FILE

    path, data = os.path.join(folder, RESULTS_FILE), {}
    if os.path.exists(path):  # an unfinished or older run: recorded as unknown
        with open(path) as fp:
            data = json.load(fp)
    run = data.get("run", {})
    return {"folder": folder, "made_by": common.made_by(data.get("provenance")),
            "preset": run.get("preset"), "seed": run.get("seed"),
            "subgoals": run.get("subgoals")}  # fmt: skip


def compare(a_folder: str, b_folder: str, set_name: str) -> dict:
    """The comparison's numbers; `common.RefusedError` if the runs' games differ or one has
    no per-game outcomes on the set."""
    a, b = (common.read_games(f, set_name) for f in (a_folder, b_folder))
    for folder, games in ((a_folder, a), (b_folder, b)):
        if games is None:
            raise common.RefusedError(f"{common.games_file(folder, set_name)} not found: "
                                      "is the run finished, and did it play that set?")  # fmt: skip
    common.check_same_games(a, b)
    as_string = lambda g: "".join("1" if s else "0" for s in g.success)  # noqa: E731
    return {
        "set": set_name,
        "games": int(a.success.size),
        "a": {**run_record(a_folder), "success": float(a.success.mean())},
        "b": {**run_record(b_folder), "success": float(b.success.mean())},
        "sign_test_b_vs_a": manager_rl.sign_test(as_string(a), as_string(b)),
        "bootstrap_b_over_a": common.paired_bootstrap([(b, a)]),
    }


def markdown(data: dict, meta: dict) -> str:
    a, b, test = data["a"], data["b"], data["sign_test_b_vs_a"]
    label = lambda r: f"{r['folder']} ({common.commit_label(r['made_by'])})"  # noqa: E731
    return "\n".join([
        f"# Run B against run A on `{data['set']}` ({data['games']} games, the same in both)",
        "",
        "| run | success |",
        "|---|---|",
        f"| A: {label(a)} | {a['success']:.3f} |",
        f"| B: {label(b)} | {b['success']:.3f} |",
        "",
        f"- B minus A: {b['success'] - a['success']:+.3f}.",
        f"- Sign test (exact, two-sided, over the games whose outcome differs): B solves "
        f"{test['wins']} that A does not, A {test['losses']} that B does not, "
        f"p = {test['p_two_sided']:.2g}.",
        f"- B exceeds A: {common.claim_text(data['bootstrap_b_over_a'])}.",
        "",
        common.bootstrap_description("in mean success, B minus A (one pair of runs)"),
        "",
        common.provenance_line(meta),
    ])  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--a", required=True, help="the first run's folder (the baseline)")
    parser.add_argument("--b", required=True, help="the second run's folder")
    parser.add_argument("--set", default="adapt", help="the evaluation set: adapt or test")
    parser.add_argument("--name", default=None, help="result file: compare_<name>")
    parser.add_argument("--results", default=common.RESULTS)
    args = parser.parse_args(argv)
    began, started = time.perf_counter(), common.now()
    try:
        data = compare(args.a, args.b, args.set)
    except common.RefusedError as error:
        print(f"compare_runs: {error}", file=sys.stderr)
        return 2
    meta = common.provenance(argv, started, began)
    data |= meta
    common.write_results(f"compare_{args.name or args.set}", data, markdown(data, meta),
                         args.results)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
