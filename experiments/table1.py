"""The paper's Table 1 (with Table 2's ADaPT rows for context), ours beside the paper's.

    python experiments/table1.py --preset cpu --seeds 0 1 2      # train what is missing
    python experiments/table1.py --preset cpu --seeds 0 --no-train   # tabulate what exists

Rows, each on the generated test split and on ADaPT's 200 games:
  * SCOPE (LLM subgoals), SCOPE hand-engineered subgoals, non-hierarchical: one pipeline
    run each (`scope-jax run --subgoals llm|hand|flat`); per seed they share one dataset,
    autoencoder and EWM (`experiments/common.py`);
  * SCOPE without manager RL: the hand run's employee (after its CEM), guided by the
    hand-engineered subgoal sequence of a validation trajectory with the game's goal;
  * the planner (the ceiling) and a random agent (the floor), same games and budgets;
  * flat PPO with and without the action mask, read from experiments/ppo_flat.py's
    result file when it is there (`ppo_flat_<preset>.json`).
Mean +- std over the seeds that finished (n is given per row).  Output:
experiments/results/table1_<preset>.{json,md}.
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

ROWS = (  # (key, label, paper success)
    ("llm", "SCOPE (LLM subgoals)", 0.56),
    ("hand", "SCOPE hand-engineered subgoals", 0.58),
    ("no-manager-rl", "SCOPE without manager RL (fixed hand-engineered sequences)", 0.24),
    ("flat", "non-hierarchical", 0.28),
    ("oracle", "oracle: the planner (ceiling)", None),
    ("random", "random agent (floor)", None),
    ("ppo", "flat PPO (rejax), no action mask", None),
    ("ppo-masked", "flat PPO (rejax), with the action mask", None),
)
PPO_VARIANTS = {"ppo": "plain", "ppo-masked": "masked"}  # row -> experiments/ppo_flat.py's
TRAINED = ("llm", "hand", "flat")
ADAPT_ROWS = (("ADaPT GPT-3.5", 0.52), ("ADaPT GPT-4o", 0.58), ("ADaPT Mistral Small 3", 0.58),
              ("ADaPT GPT-4o mini", 0.43))  # fmt: skip
SETS = ("test", "adapt")
# The paper's ordering, hand-engineered >= LLM > non-hierarchical > without manager RL,
# as pairwise claims (higher row, lower row, strict).
PAPER_ORDER = (("hand", "llm", False), ("llm", "flat", True), ("flat", "no-manager-rl", True))


def baseline_rows(root: str, preset: str, seed: int) -> dict:
    """{row: {set: summary}} of the rows that are no trained manager, for one seed
    (cached in the seed's folder: they are a pure function of the hand run and the seed)."""
    from scope_jax import keys
    from scope_jax.evaluation import baselines
    from scope_jax.evaluation.games import adapt_path, as_task, load_games
    from scope_jax.pipeline.budget import HELDOUT
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.pipeline.starts import split_tasks
    from scope_jax.pipeline.trained import load_run
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    path = os.path.join(os.path.dirname(common.run_folder(root, preset, seed, "llm")),
                        "baseline_rows.json")  # fmt: skip
    if os.path.exists(path):
        with open(path) as fp:
            return json.load(fp)
    began = time.perf_counter()
    run = load_run(common.run_folder(root, preset, seed, "hand"))
    world, tables, book = default_world(), default_tokenizer().tables, default_book()
    b = run.budget
    test_seed = keys.seed_for(seed, "evaluation", keys.HELDOUT)
    sets = {"test": as_task(split_tasks(run.dataset, "test", world, b.evaluation.test_games,
                                        test_seed))}  # fmt: skip
    adapt = adapt_path(b.evaluation.adapt_file)
    if adapt is not None:
        sets["adapt"] = load_games(adapt, book, world)[0]
    width = rollout_width(run.config, *(t.commands for t in sets.values()))
    models = rollout_models(run.config, width)
    sequences = baselines.sequences_by_goal(run.dataset[HELDOUT], "hand", world,
                                            b.subgoal_budget)  # fmt: skip
    key = keys.key_for(seed, "evaluation", keys.MEASURE)
    rows: dict = {"no-manager-rl": {}, "random": {}, "oracle": {}}
    for name, task in sets.items():
        proposals, covered = baselines.proposals_for(task, sequences, world.n_items,
                                                     b.subgoal_budget)  # fmt: skip
        rows["no-manager-rl"][name] = baselines.fixed_sequence_success(
            models, run.agent, world, tables, task, proposals, key, b.subgoal_budget,
            b.rollout_steps,
        ) | {"games_with_a_validation_sequence": float(covered.mean())}  # fmt: skip
        rows["random"][name] = baselines.random_agent_success(
            models, world, tables, task, key, b.subgoal_budget, b.rollout_steps
        )
        rows["oracle"][name] = baselines.planner_success(
            world, task, b.subgoal_budget * b.rollout_steps
        )
    rows["seconds"] = time.perf_counter() - began
    with open(path, "w") as fp:
        json.dump(rows, fp, indent=2, sort_keys=True)
    return rows


def ppo_rows(results: str, preset: str, seed: int) -> dict:
    """{row: {set: summary}} of `experiments/ppo_flat.py`'s result for one seed, if any."""
    path = os.path.join(results, f"ppo_flat_{preset}.json")
    if not os.path.exists(path):
        return {}
    with open(path) as fp:
        variants = json.load(fp)["variants"]
    return {row: variants[v]["per_seed"][str(seed)] for row, v in PPO_VARIANTS.items()
            if str(seed) in variants.get(v, {}).get("per_seed", {})}  # fmt: skip


def seed_rows(root: str, preset: str, seed: int, train: bool, progress: bool) -> dict | None:
    """{row: {set: summary}} for one seed, or None if its runs are not all finished."""
    from scope_jax.pipeline.run import RESULTS_FILE

    rows = {}
    for variant in TRAINED:
        folder = common.run_folder(root, preset, seed, variant)
        if train:
            common.variant_run(root, preset, seed, variant, progress=progress)
        results = os.path.join(folder, RESULTS_FILE)
        if not os.path.exists(results):
            return None
        with open(results) as fp:
            summary = json.load(fp)
        rows[variant] = summary["stages"]["evaluation"]["sets"]
    rows |= {k: v for k, v in baseline_rows(root, preset, seed).items() if k != "seconds"}
    return rows


def aggregate(per_seed: dict[int, dict]) -> dict:
    table = {}
    for key, _, _ in ROWS:
        table[key] = {}
        for set_name in SETS:
            values = [rows[key][set_name]["success"] for rows in per_seed.values()
                      if set_name in rows.get(key, {})]  # fmt: skip
            if values:
                table[key][set_name] = {"mean": float(np.mean(values)),
                                        "std": float(np.std(values)), "n": len(values),
                                        "values": values}  # fmt: skip
    return table


def ordering(table: dict) -> dict:
    """{set: [claim]}: each pairwise claim of the paper's ordering, checked on our means.

    A claim holds when the means satisfy it (`>=` or `>`).  `beyond_spread` says whether
    the difference, either way, is larger than the larger (population) std of the two
    rows over seeds: a rough guide, not a test (with 2 seeds that std is half the range),
    and None with one seed, where there is no spread to compare with.  For a claim that
    fails, True means the reversal is beyond the spread."""
    out = {}
    for set_name in SETS:
        claims = []
        for higher, lower, strict in PAPER_ORDER:
            a, b = table.get(higher, {}).get(set_name), table.get(lower, {}).get(set_name)
            if not a or not b:
                continue
            difference = a["mean"] - b["mean"]
            spread = max(a["std"], b["std"]) if min(a["n"], b["n"]) > 1 else None
            claims.append({
                "higher": higher, "lower": lower, "relation": ">" if strict else ">=",
                "difference": difference,
                "holds": bool(difference > 0 if strict else difference >= 0),
                "beyond_spread": None if spread is None else bool(abs(difference) > spread),
            })  # fmt: skip
        out[set_name] = claims
    return out


def _ordering_lines(order: dict) -> list[str]:
    labels = {"llm": "LLM", "hand": "hand", "flat": "non-hierarchical",
              "no-manager-rl": "without manager RL"}  # fmt: skip
    lines = ["", "The paper's ordering (hand ≥ LLM > non-hierarchical > without manager RL) on "
                 "our means:", ""]  # fmt: skip
    for set_name, claims in order.items():
        parts = []
        for c in claims:
            spread = {None: "", True: ", beyond the seeds' spread",
                      False: ", within the seeds' spread"}[c["beyond_spread"]]  # fmt: skip
            relation = {">=": "≥", ">": ">"}[c["relation"]]
            parts.append(f"{labels[c['higher']]} {relation} {labels[c['lower']]}: "
                         f"{'holds' if c['holds'] else 'does not hold'} "
                         f"({c['difference']:+.3f}{spread})")  # fmt: skip
        lines.append(f"- {set_name}: " + ("; ".join(parts) or "not measured"))
    return lines


def _cell(entry) -> str:
    if not entry:
        return "-"
    text = f"{entry['mean']:.3f}"
    return text + (f" ± {entry['std']:.3f} (n={entry['n']})" if entry["n"] > 1 else " (n=1)")


def markdown(table: dict, preset: str, seeds: list[int], meta: dict) -> str:
    lines = [
        f"# Table 1, `{preset}` preset: ultimate success (seeds {', '.join(map(str, seeds))})",
        "",
        "| setting | ours, test split | ours, ADaPT 200 | paper |",
        "|---|---|---|---|",
    ]
    for key, label, paper in ROWS:
        row = table.get(key, {})
        lines.append(f"| {label} | {_cell(row.get('test'))} | {_cell(row.get('adapt'))} | "
                     f"{'-' if paper is None else paper} |")  # fmt: skip
    for label, paper in ADAPT_ROWS:
        lines.append(f"| {label} (paper's Table 2) | - | - | {paper} |")
    lines += _ordering_lines(ordering(table))
    lines += ["", common.provenance_line(meta)]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=("smoke", "quick", "cpu", "paper"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--root", default=common.DEFAULT_ROOT, help="where the runs live")
    parser.add_argument(
        "--no-train", action="store_true", help="tabulate the finished seeds only; train nothing"
    )
    parser.add_argument("--results", default=common.RESULTS, help="where the table goes")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    began, started = time.perf_counter(), common.now()
    common.enable_compilation_cache(args.root)
    per_seed = {}
    for seed in args.seeds:
        rows = seed_rows(args.root, args.preset, seed, not args.no_train, not args.quiet)
        if rows is None:
            print(f"seed {seed}: runs not finished, left out", file=sys.stderr)
            continue
        per_seed[seed] = rows | ppo_rows(args.results, args.preset, seed)
    if not per_seed:
        print("no seed has finished runs: nothing to tabulate", file=sys.stderr)
        return 1
    table = aggregate(per_seed)
    meta = common.provenance(argv, started, began)
    seeds = sorted(per_seed)
    paper = {k: p for k, _, p in ROWS}
    data = {"preset": args.preset, "seeds": seeds, "table": table, "per_seed": per_seed,
            "paper": paper, "paper_adapt": dict(ADAPT_ROWS), "ordering": ordering(table),
            **meta}  # fmt: skip
    common.write_results(f"table1_{args.preset}", data, markdown(table, args.preset, seeds, meta),
                         args.results)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
