"""Which evaluation games have goals the training data never shows, and how the agent and
the random agent do on them, for finished runs (nothing is trained or played: the
evaluation stage's per-game outcomes are read).

    python experiments/goal_coverage.py --runs runs/cpu-llm-seed0 runs/cpu-llm-seed1

The dataset is split by task instance (goal and command set, `data.demos.split_by_task`).
A goal whose tasks come in a single instance (its recipe tree admits no other distractor
draw) has all of its ~50 trajectories in one instance, so the whole goal lands in one
split: when that split is the test split, the goal is never seen in training and the test
split holds the same task ~50 times. This script measures what that does to the figures:
per set (the generated test split, ADaPT's 200 games), split by whether the goal occurs
in the run's train split,

* games, distinct task instances and goals;
* the agent's ultimate success and the random agent's at the same budget (the evaluation
  stage's own per-game outcomes, game for game);
* the same split by the planner's plan length (the buckets of the evaluation report);
* the instance-weighted success (every distinct instance counted once, its games
  averaged): the figure without the duplicates' weight;
* the goals that lose most games.

Writes `experiments/results/goal_coverage_<preset>_<tag>.{json,md}` (tag: `seed<k>` for
one run, `seeds<k..>` for several).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import common  # noqa: E402

SEEN, UNSEEN = "goal seen in train", "goal unseen in train"
TOP_GOALS = 8
SET_NAMES = {"test": "generated test split", "adapt": "ADaPT's 200 games"}


def group_figures(success, random, keys) -> dict:
    """Games, distinct instances, agent and random success, and the instance-weighted
    success over the games given (parallel lists)."""
    import numpy as np

    success, random = np.asarray(success, bool), np.asarray(random, bool)
    by_instance = collections.defaultdict(list)
    for s, k in zip(success, keys, strict=True):
        by_instance[k].append(s)
    n = int(success.size)
    return {
        "games": n,
        "instances": len(by_instance),
        "goals": len({k[0] for k in keys}),
        "success": float(success.mean()) if n else None,
        "random_success": float(random.mean()) if n else None,
        "instance_weighted_success": (
            float(np.mean([np.mean(v) for v in by_instance.values()])) if n else None
        ),
        "most_games_of_one_instance": max((len(v) for v in by_instance.values()), default=0),
    }


def coverage(goals, commands, success, random, lengths, train_goals, names) -> dict:
    """The figures of one set: overall and per seen / unseen goal, per plan-length bucket,
    and the goals losing most games."""
    from scope_jax.evaluation.reports import PLAN_BUCKETS, bucket_name, instance_keys

    keys = instance_keys(goals, commands)
    seen = [int(g) in train_goals for g in goals]
    out = {"all": group_figures(success, random, keys), "groups": {}, "by_plan_length": {}}
    for label, want in ((SEEN, True), (UNSEEN, False)):
        pick = [i for i, s in enumerate(seen) if s == want]
        out["groups"][label] = group_figures([success[i] for i in pick],
                                             [random[i] for i in pick],
                                             [keys[i] for i in pick])  # fmt: skip
    for low, high in PLAN_BUCKETS:
        upper = 10**9 if high is None else high  # the last bucket is unbounded
        row = {}
        for label, want in (("all", None), (SEEN, True), (UNSEEN, False)):
            pick = [i for i, L in enumerate(lengths) if low <= L <= upper
                    and (want is None or seen[i] == want)]  # fmt: skip
            row[label] = group_figures([success[i] for i in pick], [random[i] for i in pick],
                                       [keys[i] for i in pick])  # fmt: skip
        out["by_plan_length"][bucket_name(low, high)] = row
    lost = collections.Counter(int(g) for g, s in zip(goals, success, strict=True) if not s)
    played = collections.Counter(int(g) for g in goals)
    out["most_lost_goals"] = [
        {"goal": names[g], "lost": n, "games": played[g], "seen_in_train": g in train_goals}
        for g, n in lost.most_common(TOP_GOALS)
    ]
    return out


def measure_run(folder: str) -> dict:
    import numpy as np

    from scope_jax.evaluation.games import adapt_path, load_games
    from scope_jax.evaluation.reports import plan_lengths
    from scope_jax.pipeline.evaluation import test_games
    from scope_jax.pipeline.trained import load_run
    from scope_jax.world.compiled import default_book, default_world

    run = load_run(folder)
    world, book = default_world(), default_book()
    with open(os.path.join(folder, "evaluation", "result.json")) as fp:
        evaluation = json.load(fp)["metrics"]["sets"]
    train_goals = {int(g) for g in np.asarray(run.dataset["train"].demos.tasks(world).goal)}
    # Each set's tasks, with the goal names its per-game rows record.
    test = test_games(run.dataset, world, run.identity["seed"], run.budget.evaluation.test_games)
    tasks = {"test": (test, [book.items[int(g)] for g in np.asarray(test.goal)])}
    path = adapt_path(run.budget.evaluation.adapt_file)
    if path is not None and "adapt" in evaluation:
        adapt, meta, _ = load_games(path, book, world)
        tasks["adapt"] = (adapt, [m["goal"] for m in meta])
    sets = {}
    for name, (task, names) in tasks.items():
        games = common.read_games(folder, name)
        randoms = common.solved_games(evaluation[name]["random_agent"].get("solved"), name)
        if games is None or randoms is None:
            raise SystemExit(f"{folder}: set {name!r} has no per-game outcomes of the agent "
                             "or of the random agent")  # fmt: skip
        goals = np.asarray(task.goal)
        recorded = [r.get("goal") for r in games.identity]
        if recorded != names:
            raise SystemExit(f"{folder}: set {name!r}: the per-game rows are not the tasks "
                             "this code rebuilds (another split or task file)")  # fmt: skip
        sets[name] = coverage(goals, np.asarray(task.commands), games.success,
                              randoms.success, plan_lengths(world, task), train_goals,
                              book.items)  # fmt: skip
    return {"folder": folder, "seed": run.identity["seed"], "preset": run.identity["preset"],
            "made_by": common.run_made_by(folder), "train_goals": len(train_goals),
            "sets": sets}  # fmt: skip


def fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def table(data: dict) -> str:
    lines = [
        "# Evaluation games whose goal the training data never shows",
        "",
        common.provenance_line(data),
        "",
        "The dataset is split by task instance, so a goal with a single instance lands "
        "whole in one split. Per run and set: the agent's ultimate success beside the random "
        "agent's (the evaluation stage's own per-game outcomes); *inst.-weighted*: every "
        "distinct task instance counted once.",
    ]
    for entry in data["runs"]:
        lines += ["", f"**seed {entry['seed']}** (`{entry['folder']}`, {entry['train_goals']} "
                  "train goals)"]  # fmt: skip
        for set_name, s in entry["sets"].items():
            lines += [
                "",
                f"*{SET_NAMES.get(set_name, set_name)}*:",
                "",
                "| games | n | instances | goals | most games of one instance | ours | random "
                "| ours, inst.-weighted |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for label, g in [("all", s["all"]), *s["groups"].items()]:
                lines.append(f"| {label} | {g['games']} | {g['instances']} | {g['goals']} | "
                             f"{g['most_games_of_one_instance']} | {fmt(g['success'])} | "
                             f"{fmt(g['random_success'])} | "
                             f"{fmt(g['instance_weighted_success'])} |")  # fmt: skip
            lines += ["", "| plan length | " + " | ".join(
                f"{lab}: n / ours / random" for lab in ("all", SEEN, UNSEEN)) + " |",
                "|---|---|---|---|"]  # fmt: skip
            for bucket, row in s["by_plan_length"].items():
                cells = [f"{r['games']} / {fmt(r['success'])} / {fmt(r['random_success'])}"
                         for r in row.values()]  # fmt: skip
                lines.append(f"| {bucket} | " + " | ".join(cells) + " |")
            lines += [
                "",
                "Goals losing most games: "
                + ", ".join(
                    f"{g['goal'].removeprefix('minecraft:')} {g['lost']}/{g['games']}"
                    f"{'' if g['seen_in_train'] else ' (unseen)'}"
                    for g in s["most_lost_goals"]
                ),
            ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, help="finished run folders")
    parser.add_argument("--tag", default=None, help="file tag (default: from the seeds)")
    args = parser.parse_args(argv)
    started, began = common.now(), time.perf_counter()
    runs = [measure_run(folder) for folder in args.runs]
    presets = {r["preset"] for r in runs}
    if len(presets) != 1:
        raise SystemExit(f"the runs are of different presets: {sorted(presets)}")
    preset = presets.pop()
    seeds = [r["seed"] for r in runs]
    tag = args.tag or (f"seed{seeds[0]}" if len(seeds) == 1
                       else "seeds" + "".join(str(s) for s in seeds))  # fmt: skip
    data = {"runs": runs, **common.provenance(argv, started, began, preset)}
    common.write_results(f"goal_coverage_{preset}_{tag}", data, table(data))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
