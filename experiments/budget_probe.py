"""A finished run's agent at other acting budgets: more manager proposals a game, or more
employee steps a subgoal, on the evaluation's own test games. Nothing is trained.

    python experiments/budget_probe.py --run runs/cpu-hand-seed2 --budgets 10x8 20x8 \\
        --min-plan 9 --tag hand

A budget `PxS` is P manager proposals a game, S employee steps a subgoal (the presets'
`subgoal_budget` and `rollout_steps`; the cpu preset plays 10x8). `subgoal_fit.py`
measures where a decomposition's true subgoals exceed the preset's budget; this script
tests whether that is what loses the games: the same agent, games and key as the run's
evaluation stage, only the budget changed. Those two figures are also the manager CEM
stage's (its identity holds them), so a linked run (`acting.py`'s way) cannot change
them; here the trained agent is evaluated directly (`pipeline.trained.load_run`).

`--min-plan` keeps only the test games whose planner plan has at least that many steps
(the long plans the budget can bind on; fewer games, less time), each game with its own key
of the evaluation stage's batch (`evaluation.hierarchical.game_keys`). The run's own
budget is always played first and must repeat the evaluation stage's per-game outcomes on
those games, the agent's and the random agent's, or the script stops: otherwise a
difference could be the subset, not the budget.
Per budget: success (all kept games and by plan length) beside the random agent at the
same budget, proposals made a game, how failed games spent their proposals
(`reports.budget_use`), and an exact sign test against the run's own budget over the
games whose outcome differs.

Writes `experiments/results/budget_probe_<preset>_seed<k>[_<tag>].{json,md}`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import common  # noqa: E402


def parse_budget(text: str) -> tuple[int, int]:
    """'PxS' -> (proposals a game, employee steps a subgoal)."""
    try:
        proposals, steps = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a budget is PxS (proposals x employee steps, e.g. 20x8), got {text!r}"
        ) from None
    if proposals < 1 or steps < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: both figures must be >= 1")
    return proposals, steps


def budget_name(budget: tuple[int, int]) -> str:
    return f"{budget[0]}x{budget[1]}"


def play(run, task, lengths, game_keys, proposals: int, steps: int) -> dict:
    """The run's agent and the random agent on `task` at one budget, each game with its key
    in the evaluation stage's batch (`game_keys`)."""
    import numpy as np

    from scope_jax.evaluation.baselines import random_agent_success
    from scope_jax.evaluation.games import evaluate_games, game_rows
    from scope_jax.evaluation.hierarchical import solved_string
    from scope_jax.evaluation.reports import budget_use, success_by_plan_length
    from scope_jax.pipeline.budget import acting
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    world, tables = default_world(), default_tokenizer().tables
    models = rollout_models(run.config, rollout_width(run.config, task.commands))
    began = time.perf_counter()
    summary, trace = evaluate_games(models, run.agent, world, tables, task, game_keys, proposals,
                                    steps, decomposition=run.budget.decomposition,
                                    **acting(run.budget))  # fmt: skip
    rows = game_rows(trace)
    success = np.array([r["success"] for r in rows], bool)
    subgoals = np.array([r["subgoals"] for r in rows])
    reached = np.array([r["subgoals_reached"] for r in rows])
    random = random_agent_success(models, world, tables, task, game_keys, proposals, steps, lengths)
    return {
        "proposals": proposals,
        "employee_steps": steps,
        "success": float(success.mean()),
        "random_success": random["success"],
        "by_plan_length": success_by_plan_length(success, lengths),
        "random_by_plan_length": random["success_by_plan_length"],
        "subgoals_per_game": float(subgoals.mean()),
        "budget_use": budget_use(success, subgoals, reached, lengths, proposals),
        "solved": solved_string(success),
        "random_solved": random["solved"],
        "seconds": time.perf_counter() - began,
    }


def fmt(x, digits=3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def table(data: dict) -> str:
    import manager_rl

    lines = [
        f"# The agent of `{data['run']}` at other budgets",
        "",
        common.provenance_line(data),
        "",
        f"The run's agent ({data['decomposition']} subgoals, seed {data['seed']}) on its "
        f"evaluation's test games whose planner plan has at least {data['min_plan']} steps "
        f"({data['games']} games), the evaluation stage's key; budget PxS: P manager "
        "proposals a game, S employee steps a subgoal. The run's own budget "
        f"({data['own_budget']}) repeats the evaluation stage's outcome on every one of "
        "these games. *spent*: of the failed games, the share that made and reached every "
        "proposal.",
        "",
        "| budget | success (random) | by plan length: ours / random | proposals a game "
        "| spent, by plan length | sign test vs own budget: won / lost, p |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in data["budgets"].items():
        random = row["random_by_plan_length"]
        lengths = ", ".join(
            f"{bucket}: {fmt(v['success'])} / {fmt(random[bucket]['success'])}"
            for bucket, v in row["by_plan_length"].items()
            if v["games"]
        )
        spent = ", ".join(
            f"{bucket}: {fmt(v['budget_spent'])}"
            for bucket, v in row["budget_use"].items()
            if v["games"]
        )
        lines.append(
            f"| {name} | {fmt(row['success'])} ({fmt(row['random_success'])}) | {lengths} | "
            f"{row['subgoals_per_game']:.2f} | {spent} | "
            f"{manager_rl.sign_test_cell(row.get('sign_test'))} |"
        )
    lines += ["", "Sign test: exact, two-sided, over the games whose outcome differs."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument("--budgets", nargs="+", type=parse_budget, required=True,
                        help="budgets PxS beside the run's own (e.g. 20x8 10x16)")  # fmt: skip
    parser.add_argument(
        "--min-plan",
        type=int,
        default=0,
        help="keep the test games whose plan has at least this many steps",
    )
    parser.add_argument("--tag", default=None)
    parser.add_argument("--results", default=common.RESULTS)
    args = parser.parse_args(argv)
    started, began = common.now(), time.perf_counter()

    import jax
    import manager_rl
    import numpy as np

    from scope_jax import keys
    from scope_jax.evaluation.hierarchical import solved_string
    from scope_jax.evaluation.reports import plan_lengths
    from scope_jax.pipeline.evaluation import NAME, test_games
    from scope_jax.pipeline.trained import load_run
    from scope_jax.world.compiled import default_world

    run = load_run(args.run)
    world, b, seed = default_world(), run.budget, run.identity["seed"]
    task = test_games(run.dataset, world, seed, b.evaluation.test_games)
    lengths = plan_lengths(world, task)
    recorded = common.read_games(args.run, "test")
    if recorded is None:
        parser.error(f"{args.run} has no evaluation/test_games.jsonl")
    with open(os.path.join(args.run, "evaluation", "result.json")) as fp:
        random_solved = json.load(fp)["metrics"]["sets"]["test"]["random_agent"]["solved"]
    keep = np.flatnonzero(lengths >= args.min_plan)
    if keep.size == 0:
        parser.error(f"no test game has a plan of {args.min_plan} steps or more")
    # Each kept game keeps its key in the evaluation stage's batch of all the test games.
    game_keys = jax.random.split(keys.key_for(seed, NAME, keys.MEASURE), lengths.size)[keep]
    task = jax.tree.map(lambda x: x[keep], task)
    lengths = lengths[keep]
    own = (b.subgoal_budget, b.rollout_steps)
    budgets = [own] + [x for x in args.budgets if x != own]
    rows = {}
    for proposals, steps in budgets:
        name = budget_name((proposals, steps))
        rows[name] = play(run, task, lengths, game_keys, proposals, steps)
        if (proposals, steps) == own:
            recorded_random = "".join(random_solved[i] for i in keep)
            for who, got, expected in (
                ("agent", rows[name]["solved"], solved_string(recorded.success[keep])),
                ("random agent", rows[name]["random_solved"], recorded_random),
            ):
                if got != expected:
                    differ = sum(a != b for a, b in zip(got, expected, strict=True))
                    raise SystemExit(
                        f"{args.run}: at its own budget {name} the {who} does not repeat the "
                        f"evaluation stage on the kept games ({differ} of {keep.size} "
                        "differ), so the probe would not be paired"
                    )
        else:
            rows[name]["sign_test"] = manager_rl.sign_test(rows[budget_name(own)]["solved"],
                                                           rows[name]["solved"])  # fmt: skip
        print(f"{name}: success {rows[name]['success']:.3f} "
              f"({rows[name]['seconds']:.0f} s)", flush=True)  # fmt: skip
    data = {
        "run": args.run,
        "seed": seed,
        "decomposition": b.decomposition,
        "made_by": common.run_made_by(args.run),
        "min_plan": args.min_plan,
        "games": int(keep.size),
        "game_indices": keep.tolist(),
        "own_budget": budget_name(own),
        "budgets": rows,
        **common.provenance(argv, started, began, run.identity["preset"]),
    }  # fmt: skip
    stem = f"budget_probe_{run.identity['preset']}_seed{seed}" + (
        f"_{args.tag}" if args.tag else "")  # fmt: skip
    common.write_results(stem, data, table(data), args.results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
