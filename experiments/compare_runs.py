"""Two finished pipeline runs on the same games: did B solve more than A, and is it more
than chance?

    python experiments/compare_runs.py --a runs/cpu-old --b runs/cpu-new --set adapt
    python experiments/compare_runs.py --a old-seed0 old-seed1 --b new-seed0 new-seed1

For a set both runs played (`adapt`: ADaPT's 200, the same games for every run; `test`:
the generated split, the same games only for runs of one dataset), each run's success,
the exact two-sided sign test over the games whose outcome differs, and the paired
bootstrap over games of "B's success exceeds A's" (`common.paired_bootstrap`). Refused
(exit 2) when the two files are not outcomes on the same games in the same order.

Several runs in `--a` and `--b` (one a seed, say) are paired in order, each pair on the
same games; the figures are then pooled over the pairs: success over all their games, the
sign test over all their differing games, the bootstrap within each pair, pooled.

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


def read_pair(a_folder: str, b_folder: str, set_name: str):
    """The two runs' per-game outcomes on the set, checked to be the same games;
    `common.RefusedError` if they differ or one run has none on the set."""
    a, b = (common.read_games(f, set_name) for f in (a_folder, b_folder))
    for folder, games in ((a_folder, a), (b_folder, b)):
        if games is None:
            raise common.RefusedError(f"{common.games_file(folder, set_name)} not found: "
                                      "is the run finished, and did it play that set?")  # fmt: skip
    common.check_same_games(a, b)
    return a, b


def compare(a_folder: str, b_folder: str, set_name: str, games=None) -> dict:
    """The comparison's numbers, from `games` (`read_pair`'s, read here when not given);
    `common.RefusedError` if the runs' games differ or one has no per-game outcomes on the
    set."""
    a, b = games if games is not None else read_pair(a_folder, b_folder, set_name)
    as_string = lambda g: "".join("1" if s else "0" for s in g.success)  # noqa: E731
    return {
        "set": set_name,
        "games": int(a.success.size),
        "a": {**run_record(a_folder), "success": float(a.success.mean())},
        "b": {**run_record(b_folder), "success": float(b.success.mean())},
        "sign_test_b_vs_a": manager_rl.sign_test(as_string(a), as_string(b)),
        "bootstrap_b_over_a": common.paired_bootstrap([(b, a)]),
    }


def compare_pairs(a_folders: list[str], b_folders: list[str], set_name: str) -> dict:
    """Several pairs of runs (one a seed, say), each pair on the same games: each pair's
    comparison, and the pooled figures: success over all the pairs' games, the sign test
    over their differing games, and the paired bootstrap within each pair, pooled
    (`common.paired_bootstrap`, as over seeds)."""
    if len(a_folders) != len(b_folders):
        raise common.RefusedError(f"{len(a_folders)} A runs against {len(b_folders)} B runs: "
                                  "give one B run for each A run, in the same order")  # fmt: skip
    folders = list(zip(a_folders, b_folders, strict=True))
    read = [read_pair(a, b, set_name) for a, b in folders]  # each run's games read once
    pairs = [compare(a, b, set_name, g) for (a, b), g in zip(folders, read, strict=True)]
    games = sum(p["games"] for p in pairs)
    pooled = {side: sum(p[side]["success"] * p["games"] for p in pairs) / games
              for side in ("a", "b")}  # fmt: skip
    wins = sum(p["sign_test_b_vs_a"]["wins"] for p in pairs)
    losses = sum(p["sign_test_b_vs_a"]["losses"] for p in pairs)
    return {"set": set_name, "games": games, "pairs": pairs,
            "a_success": pooled["a"], "b_success": pooled["b"],
            "sign_test_b_vs_a": manager_rl.sign_test_of_counts(wins, losses),
            "bootstrap_b_over_a": common.paired_bootstrap([(b, a) for a, b in read])}  # fmt: skip


def markdown_pairs(data: dict, meta: dict) -> str:
    test = data["sign_test_b_vs_a"]
    label = lambda r: f"{r['folder']} ({common.commit_label(r['made_by'])})"  # noqa: E731
    lines = [f"# Runs B against runs A on `{data['set']}`, {len(data['pairs'])} pairs "
             f"({data['games']} games in all, each pair on the same games)", "",
             "| pair | A | B | A success | B success | B wins / losses, p |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for k, p in enumerate(data["pairs"]):
        t = p["sign_test_b_vs_a"]
        lines.append(f"| {k} | {label(p['a'])} | {label(p['b'])} | {p['a']['success']:.3f} | "
                     f"{p['b']['success']:.3f} | {t['wins']} / {t['losses']}, "
                     f"{t['p_two_sided']:.2g} |")  # fmt: skip
    lines += [
        "",
        f"- Pooled: A {data['a_success']:.3f}, B {data['b_success']:.3f}, B minus A "
        f"{data['b_success'] - data['a_success']:+.3f}.",
        f"- Sign test over the pairs' differing games (exact, two-sided): B solves "
        f"{test['wins']} that A does not, A {test['losses']} that B does not, "
        f"p = {test['p_two_sided']:.2g}.",
        f"- B exceeds A: {common.claim_text(data['bootstrap_b_over_a'])}.",
        "",
        common.bootstrap_description("in mean success, B minus A"),
        "",
        common.provenance_line(meta),
    ]  # fmt: skip
    return "\n".join(lines)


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
    parser.add_argument("--a", required=True, nargs="+",
                        help="the first run's folder (the baseline); several (one a seed, "
                             "say) to pool over pairs")  # fmt: skip
    parser.add_argument(
        "--b",
        required=True,
        nargs="+",
        help="the second run's folder; as many as --a, in the same order",
    )
    parser.add_argument("--set", default="adapt", help="the evaluation set: adapt or test")
    parser.add_argument("--name", default=None, help="result file: compare_<name>")
    parser.add_argument("--results", default=common.RESULTS)
    args = parser.parse_args(argv)
    began, started = time.perf_counter(), common.now()
    several = len(args.a) > 1 or len(args.b) > 1
    try:
        if several:
            data = compare_pairs(args.a, args.b, args.set)
        else:
            data = compare(args.a[0], args.b[0], args.set)
    except common.RefusedError as error:
        print(f"compare_runs: {error}", file=sys.stderr)
        return 2
    meta = common.provenance(argv, started, began)
    data |= meta
    text = (markdown_pairs if several else markdown)(data, meta)
    common.write_results(f"compare_{args.name or args.set}", data, text, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
