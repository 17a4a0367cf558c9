"""Do the teacher's subgoals fit the agent's budget? Per decomposition and plan length,
how often a demonstration's true subgoals need more than one employee episode's steps
(one subgoal) or more than the manager's proposals (the game), beside how the finished
runs' agents used their proposals on the same plan lengths. Nothing is trained or played:
the seeds' datasets are read (built by the data stage if absent, as deterministic as the
pipeline's) and the evaluation stage's per-game outcomes are read.

    python experiments/subgoal_fit.py --preset cpu --seeds 0 1 2 \\
        --root /work/runs/experiments-c3ecbdb --outcomes experiments/runs/cpu-c3ecbdb

The agent's budget (the preset's): a manager proposes at most `subgoal_budget` subgoals a
game and the employee takes at most `rollout_steps` steps on each (Appendix B's sequences
of length 8). A true subgoal spanning more planner steps than that cannot be reached in
one employee episode (the true env keeps the progress, so a later proposal of the same
subgoal can finish it); a demonstration with more subgoals than the manager may propose
cannot be replayed subgoal by subgoal. Both are properties of the decomposition, measured
on the train split (what imitation learns from), demonstrations bucketed by their planner
steps (the pipeline's injected random actions not counted).

The agents' side, per variant run (its `evaluation/test_games.jsonl`), on the test split
bucketed by the planner's plan length as the evaluation report buckets it: success, and of
the failed games the share that made and reached every proposal the budget allows (the
manager ran out of proposals) and the mean proposals they reached.

Writes `experiments/results/subgoal_fit_<preset>[_<tag>].{json,md}`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import common  # noqa: E402

DECOMPOSITIONS = ("llm", "hand", "flat")
FIT_FIGURES = ("subgoals", "over_budget", "too_long", "longest")
USE_FIGURES = ("success", "budget_spent", "reached")
# (agent, the agent it loses to): the paper's two orderings that fail at the cpu preset.
HEAD_TO_HEAD = (("llm", "flat"), ("hand", "llm"))
LOST_FIGURES = ("all_proposals", "stalled")


def decomposition_fit(dataset, names, rollout_steps: int, subgoal_budget: int,
                      split: str = "train") -> dict:  # fmt: skip
    """{decomposition: reports.subgoal_fit} on one split of a dataset."""
    import numpy as np

    from scope_jax.evaluation.reports import planner_steps_per_subgoal, subgoal_fit

    part = dataset[split]
    demos = part.demos
    out = {}
    for name in names:
        if name not in part.subgoals:
            raise SystemExit(f"the dataset has no decomposition {name!r} "
                             f"(it has {', '.join(part.subgoals)})")  # fmt: skip
        subgoals = part.subgoals[name]
        _, _, boundaries, exists = subgoals.padded()
        plan, segments = planner_steps_per_subgoal(np.asarray(demos.injected),
                                                   np.asarray(demos.length), boundaries,
                                                   exists)  # fmt: skip
        out[name] = subgoal_fit(plan, segments, subgoals.n, rollout_steps, subgoal_budget)
    return out


def test_plan_lengths(dataset, preset: str, seed: int):
    """(the planner's plan length of every test game, their goal names), the games as the
    evaluation stage builds them."""
    import numpy as np

    from scope_jax.evaluation.reports import plan_lengths
    from scope_jax.pipeline.evaluation import test_games
    from scope_jax.pipeline.run import run_budget
    from scope_jax.world.compiled import default_book, default_world

    world, book = default_world(), default_book()
    budget = run_budget(preset, common.BASE_VARIANT)
    task = test_games(dataset, world, seed, budget.evaluation.test_games)
    return plan_lengths(world, task), [book.items[int(g)] for g in np.asarray(task.goal)]


def agents_use(outcomes: str, preset: str, seed: int, variants, lengths, goals,
               subgoal_budget: int) -> tuple[dict, dict, list[str], dict]:  # fmt: skip
    """({variant: reports.budget_use}, {folder: made_by}, variants without outcomes,
    {"a<b": reports.lost_to} for the `HEAD_TO_HEAD` pairs both of whose outcomes exist)."""
    from scope_jax.evaluation.reports import budget_use, lost_to

    use, made, missing, read = {}, {}, [], {}
    for variant in variants:
        folder = common.run_folder(outcomes, preset, seed, variant)
        games = common.read_games(folder, "test")
        if games is None or games.subgoals is None:
            missing.append(variant)
            continue
        recorded = [g.get("goal") for g in games.identity]
        if recorded != goals:
            raise SystemExit(f"{folder}: its test games are not the ones this code rebuilds "
                             "from the seed's dataset (another split or dataset)")  # fmt: skip
        use[variant] = budget_use(games.success, games.subgoals, games.reached, lengths,
                                  subgoal_budget)  # fmt: skip
        made[folder] = common.run_made_by(folder)
        read[variant] = games
    losses = {f"{a}<{b}": lost_to(read[a].success, read[b].success, read[a].subgoals,
                                  read[a].reached, lengths, subgoal_budget)
              for a, b in HEAD_TO_HEAD if a in read and b in read}  # fmt: skip
    return use, made, missing, losses


def mean_over_seeds(per_seed: list[dict], figures) -> dict:
    """{bucket: {figure: {mean, std, n}}} over the seeds' {bucket: {figure: value}}; a
    value of None (an empty bucket) is left out."""
    out = {}
    for bucket in per_seed[0]:
        out[bucket] = {}
        for figure in figures:
            values = [s[bucket][figure] for s in per_seed if s[bucket][figure] is not None]
            out[bucket][figure] = common.spread(values) if values else None
    return out


def pool_losses(per_seed: list[dict]) -> dict:
    """{"a<b": {bucket: {games, lost, won, all_proposals, stalled}}} summed over the seeds
    that have the pair (the shares pooled over the lost games), with the seeds' count."""
    out = {}
    for pair in {p for s in per_seed for p in s["lost_to"]}:
        rows = [s["lost_to"][pair] for s in per_seed if pair in s["lost_to"]]
        pooled = {}
        for bucket in rows[0]:
            cells = [r[bucket] for r in rows]
            lost = sum(c["lost"] for c in cells)
            pooled[bucket] = {
                "games": sum(c["games"] for c in cells),
                "lost": lost,
                "won": sum(c["won"] for c in cells),
                **{f: (sum((c[f] or 0.0) * c["lost"] for c in cells) / lost if lost else None)
                   for f in LOST_FIGURES},
            }  # fmt: skip
        out[pair] = {"seeds": len(rows), "buckets": pooled}
    return out


def fmt(entry, digits=3) -> str:
    if entry is None:
        return "-"
    if entry["n"] > 1 and entry["std"] is not None:
        return f"{entry['mean']:.{digits}f} ± {entry['std']:.{digits}f}"
    return f"{entry['mean']:.{digits}f}"


def table(data: dict) -> str:
    b = data["budget"]
    seeds = ", ".join(str(s) for s in data["seeds"])
    lines = [
        "# Do the teacher's subgoals fit the agent's budget?",
        "",
        common.provenance_line(data),
        "",
        f"Budget of the `{data['preset']}` preset: the manager proposes at most "
        f"{b['subgoal_budget']} subgoals a game, the employee takes at most "
        f"{b['rollout_steps']} steps on each. Mean ± sample std over seeds {seeds} "
        "(n in the JSON).",
        "",
        "**The decompositions** (train split; demonstrations bucketed by their planner steps): "
        "*subgoals*: per demonstration; *> budget*: share with more subgoals than the "
        f"manager's {b['subgoal_budget']} proposals; *> episode*: share with a subgoal "
        f"spanning more than {b['rollout_steps']} planner steps; *longest*: mean steps of "
        "the longest subgoal.",
        "",
        "| plan steps | demos | " + " | ".join(
            f"{d}: subgoals / > budget / > episode / longest" for d in data["decompositions"])
        + " |",
        "|---|---|" + "---|" * len(data["decompositions"]),
    ]  # fmt: skip
    fit = data["fit_mean"]
    first = data["decompositions"][0]
    for bucket in fit[first]:
        demos = [s["fit"][first][bucket]["demos"] for s in data["per_seed"]]
        cells = [" / ".join(fmt(fit[d][bucket][f], 1 if f in ("subgoals", "longest") else 3)
                            for f in FIT_FIGURES) for d in data["decompositions"]]  # fmt: skip
        lines.append(f"| {bucket} | {sum(demos) / len(demos):.0f} | " + " | ".join(cells) + " |")
    use = data["use_mean"]
    if use:
        lines += [
            "",
            "**The agents** (test split, the planner's plan length; the evaluation's per-game "
            "outcomes): *success*; of the failed games, *spent*: the share that made and "
            f"reached all {b['subgoal_budget']} proposals, *reached*: the mean proposals "
            "they reached.",
            "",
            "| plan length | games | "
            + " | ".join(f"{v}: success / spent / reached" for v in use)
            + " |",  # fmt: skip
            "|---|---|" + "---|" * len(use),
        ]
        any_variant = next(iter(use))
        for bucket in use[any_variant]:
            games = [s["use"][any_variant][bucket]["games"] for s in data["per_seed"]
                     if any_variant in s["use"]]  # fmt: skip
            cells = [" / ".join(fmt(use[v][bucket][f], 2 if f == "reached" else 3)
                                for f in USE_FIGURES) for v in use]  # fmt: skip
            lines.append(f"| {bucket} | {sum(games) / len(games):.0f} | " + " | ".join(cells)
                         + " |")  # fmt: skip
        counts = {v: sum(v in s["use"] for s in data["per_seed"]) for v in use}
        lines += ["", "Seeds per agent: " + ", ".join(f"{v} {n}" for v, n in counts.items())
                  + "."]  # fmt: skip
    losses = data.get("lost_to_pooled") or {}
    for pair, entry in sorted(losses.items()):
        loser, winner = pair.split("<")
        lines += [
            "",
            f"**Games {winner} solves and {loser} loses** (test split, summed over "
            f"{entry['seeds']} seeds; *lost*: {winner} solves, {loser} fails; *won*: the "
            f"reverse; of the lost games, *all proposals*: the share where {loser}'s manager "
            f"made all {b['subgoal_budget']} proposals; *stalled*: where {loser} reached at "
            "most 2 of them).",
            "",
            "| plan length | games | lost | won | all proposals | stalled |",
            "|---|---|---|---|---|---|",
        ]
        for bucket, c in entry["buckets"].items():
            shares = " | ".join("-" if c[f] is None else f"{c[f]:.3f}" for f in LOST_FIGURES)
            lines.append(f"| {bucket} | {c['games']} | {c['lost']} | {c['won']} | {shares} |")
    missing = {s["seed"]: s["missing"] for s in data["per_seed"] if s["missing"]}
    if missing:
        lines += ["", "No per-game outcomes (left out): " + "; ".join(
            f"seed {k}: {', '.join(v)}" for k, v in missing.items()) + "."]  # fmt: skip
    if data["commits"]:
        lines += ["", common.commits_line(data["commits"])]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from scope_jax.presets import PRESETS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--root", required=True,
                        help="experiment root whose <preset>/seed<k>/llm/data is each seed's "
                             "dataset (built there by the data stage if absent)")  # fmt: skip
    parser.add_argument("--outcomes", default=None,
                        help="experiment root or archive holding the variant runs' "
                             "evaluation outcomes (default: --root)")  # fmt: skip
    parser.add_argument(
        "--variants",
        nargs="+",
        default=list(DECOMPOSITIONS),
        choices=common.DATASET_SUBGOALS,
        help="decompositions to measure and runs whose agents to read",
    )
    parser.add_argument("--tag", default=None)
    parser.add_argument("--results", default=common.RESULTS)
    common.add_mixed_commits_flag(parser)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    started, began = common.now(), time.perf_counter()

    from scope_jax.pipeline.run import prepare_dataset, run_budget

    budget = run_budget(args.preset, common.BASE_VARIANT)
    outcomes = args.outcomes or args.root
    per_seed, made = [], {}
    for seed in args.seeds:
        folder = common.run_folder(args.root, args.preset, seed, common.BASE_VARIANT)
        dataset = prepare_dataset(folder, args.preset, seed, common.DATASET_SUBGOALS,
                                  progress=not args.quiet)  # fmt: skip
        fit = decomposition_fit(dataset, args.variants, budget.rollout_steps,
                                budget.subgoal_budget)  # fmt: skip
        lengths, goals = test_plan_lengths(dataset, args.preset, seed)
        use, seed_made, missing, losses = agents_use(outcomes, args.preset, seed,
                                                     args.variants, lengths, goals,
                                                     budget.subgoal_budget)  # fmt: skip
        made.update(seed_made)
        per_seed.append({"seed": seed, "dataset": os.path.join(folder, "data"), "fit": fit,
                         "use": use, "missing": missing, "lost_to": losses})  # fmt: skip
        if not args.quiet:
            print(f"seed {seed}: measured ({', '.join(use) or 'no agents'})", flush=True)
    try:
        commits = common.check_commits(made, args.allow_mixed_commits) if made else {}
    except common.RefusedError as err:
        raise SystemExit(str(err)) from None
    used = [v for v in args.variants if any(v in s["use"] for s in per_seed)]
    data = {
        "preset": args.preset,
        "seeds": args.seeds,
        "budget": {"rollout_steps": budget.rollout_steps,
                   "subgoal_budget": budget.subgoal_budget},
        "decompositions": list(args.variants),
        "per_seed": per_seed,
        "fit_mean": {d: mean_over_seeds([s["fit"][d] for s in per_seed], FIT_FIGURES)
                     for d in args.variants},
        "use_mean": {v: mean_over_seeds([s["use"][v] for s in per_seed if v in s["use"]],
                                        USE_FIGURES) for v in used},
        "lost_to_pooled": pool_losses(per_seed),
        "commits": commits,
        **common.provenance(argv, started, began, args.preset),
    }  # fmt: skip
    stem = f"subgoal_fit_{args.preset}" + (f"_{args.tag}" if args.tag else "")
    common.write_results(stem, data, table(data), args.results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
