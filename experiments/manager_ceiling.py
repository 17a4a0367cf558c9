"""Whose games are lost, the manager's or the employee's: the run's employee guided by each
game's own demonstration subgoals, beside the greedy manager.

    python experiments/manager_ceiling.py --run runs/cpu-llm-seed0

Why: manager RL can only raise held-out success as far as a better manager would take it
with the same employee. The imitation manager's targets are the subgoals of the run's
decomposition in each game's demonstration (the LLM's `f_dc` in an llm run, the inventory
after each craft in a hand run), so the *demonstration-subgoal oracle* is the manager the
imitation aims at, made perfect: at every proposal it names the game's own demonstration
subgoal after the last one the inventory satisfies (the first when none is, the goal after
the last), and the same employee, steps and retry rule play it out in the true env. Per
game:

* *manager's loss*: the oracle solves the game, the greedy manager does not (what a
  better manager, RL or not, could win with this employee);
* *employee's loss*: the oracle fails too (the employee does not reach the very subgoals
  it was trained on; no manager of these subgoals wins it);
* *greedy only*: the greedy manager solves it, the oracle does not.

Rows per set: the greedy manager after its CEM (the evaluated agent), the imitation
manager (the CEM's start), the oracle, and the paper's "without manager RL" form of the
same subgoals (`baselines.fixed_sequence_success`: proposal k is the k-th subgoal, no
adapting). Sets: the manager CEM stage's held-out games (its own key: the greedy row
there is the stage's `heldout_true_env_after` figure, checked) and train tasks (the train
split's task instances, from empty inventories), so the train / held-out gap can be read
per role. Writes `experiments/results/manager_ceiling_<preset>_seed<k>[_tag].{json,md}`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import common
import numpy as np
from manager_rl import sign_test, sign_test_cell

SETS = ("heldout", "train_tasks")


def losses(greedy, oracle) -> dict:
    """Shares of games by who loses them: greedy [G] and oracle [G] outcomes."""
    greedy, oracle = np.asarray(greedy, bool), np.asarray(oracle, bool)
    return {
        "manager_loss": float((oracle & ~greedy).mean()),
        "employee_loss": float((~oracle).mean()),
        "employee_loss_greedy_fails": float((~oracle & ~greedy).mean()),
        "greedy_only": float((greedy & ~oracle).mean()),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument("--games", type=int, default=256, help="games of each set")
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    if args.games < 1:
        parser.error("--games must be >= 1")
    import jax
    import jax.numpy as jnp

    from scope_jax import keys
    from scope_jax.agents.rollout import env_transition
    from scope_jax.evaluation import baselines
    from scope_jax.evaluation.games import as_task
    from scope_jax.evaluation.hierarchical import solved_string, summarize
    from scope_jax.evaluation.reports import plan_lengths, success_by_plan_length
    from scope_jax.pipeline import manager_cem as stage
    from scope_jax.pipeline.budget import HELDOUT, acting
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.pipeline.starts import (
        demonstration_sequences,
        heldout_seed,
        hierarchical_success,
        oracle_episodes,
        split_index,
    )
    from scope_jax.pipeline.trained import stage_outputs

    started, began = common.now(), time.perf_counter()
    after = common.load_agent(args.run, args.games, "manager_cem")
    run, budget, world, tables, ctx = after.run, after.budget, after.world, after.tables, after.ctx
    # The same agent with the manager CEM's start, the imitation manager.
    imitation_agent = after.agent.replace(manager=stage_outputs(run, "manager"))
    seed = run.identity["seed"]
    # The oracle names the subgoals the run's manager imitates: its own decomposition's.
    decomposition = budget.decomposition
    if decomposition not in run.dataset["train"].subgoals:
        raise SystemExit(f"the run's dataset holds no {decomposition!r} subgoals (it has "
                         f"{', '.join(run.dataset['train'].subgoals)})")  # fmt: skip

    def split_set(split, n, split_seed):
        """`split_tasks`'s subset, as whole tasks with their positions in the split."""
        demos = run.dataset[split].demos.tasks(world)
        index = split_index(int(demos.goal.shape[0]), n, split_seed)
        return index, jax.tree.map(lambda x: x[index], demos)

    sets = {}
    if "heldout" in args.sets:
        # The manager CEM stage's held-out games (`heldout_games`' subset and seed).
        sets["heldout"] = (HELDOUT, *split_set(HELDOUT, args.games, heldout_seed(seed)))
    if "train_tasks" in args.sets:
        index, tasks = split_set("train", args.games, ctx.seed_for("manager_ceiling"))
        sets["train_tasks"] = ("train", index, tasks)
    width = rollout_width(run.config, *(t.commands for _, _, t in sets.values()))
    models = rollout_models(run.config, width)
    key = ctx.key_for(stage.NAME, keys.MEASURE)  # the stage's own held-out key
    options = acting(budget)

    rows = {}
    for set_name, (split, index, tasks) in sets.items():
        task = as_task(tasks)
        lengths = plan_lengths(world, task)
        sequences = demonstration_sequences(run.dataset[split], index, world.n_items,
                                            decomposition)  # fmt: skip
        n = sequences[2]
        measured = {
            "greedy_after_cem": hierarchical_success(
                models, after.agent, world, tables, tasks, key, budget
            ),  # fmt: skip
            "greedy_imitation": hierarchical_success(
                models, imitation_agent, world, tables, tasks, key, budget
            ),  # fmt: skip
        }
        trace = oracle_episodes(models, after.agent, world, tables, env_transition(world),
                                budget, key, task, sequences)  # fmt: skip
        measured["oracle"] = summarize(trace) | {"solved": solved_string(trace.success)}
        fixed = np.zeros((len(n), budget.subgoal_budget, world.n_items), np.int32)
        take = min(budget.subgoal_budget, sequences[0].shape[1])
        fixed[:, :take] = sequences[0][:, :take]
        measured["fixed_sequence"] = baselines.fixed_sequence_success(
            models, after.agent, world, tables, task, jnp.asarray(fixed), key,
            budget.subgoal_budget, budget.rollout_steps, sampled_retry=options["sampled_retry"],
        )  # fmt: skip
        outcome = {name: np.array([c == "1" for c in m["solved"]]) for name, m in measured.items()}
        row = {
            "games": int(len(n)),
            "subgoals_per_demonstration": float(n.mean()),
            "demonstrations_longer_than_budget": float((n > budget.subgoal_budget).mean()),
        }
        for name, m in measured.items():
            row[name] = {k: m[k] for k in ("success", "subgoal_success", "invalid_action_rate",
                                           "solved")}  # fmt: skip
            row[name]["by_plan_length"] = success_by_plan_length(outcome[name], lengths)
        for manager in ("greedy_after_cem", "greedy_imitation"):
            row[f"losses_{manager}"] = losses(outcome[manager], outcome["oracle"])
            row[f"sign_test_oracle_vs_{manager}"] = sign_test(
                measured[manager]["solved"], measured["oracle"]["solved"])  # fmt: skip
        if set_name == "heldout":
            with open(os.path.join(args.run, stage.NAME, "result.json")) as fp:
                figure = json.load(fp)["metrics"]["heldout_true_env_after"]
            row["stage_figure"] = figure["success"]
            # Game for game, where this call measured the stage's own number of games.
            row["matches_stage"] = (figure.get("solved") == measured["greedy_after_cem"]["solved"]
                                    if figure["games"] == len(n) else None)  # fmt: skip
        rows[set_name] = row
        print(set_name, {k: measured[k]["success"] for k in measured}, flush=True)

    meta = common.provenance(argv, started, began)
    data = {**meta, "run": run.identity, "folder": args.run, "games": args.games,
            "decomposition": decomposition,
            "acting": options, "subgoal_budget": budget.subgoal_budget,
            "rollout_steps": budget.rollout_steps, "rows": rows}  # fmt: skip
    stem = f"manager_ceiling_{run.identity['preset']}_seed{seed}" + (
        f"_{args.tag}" if args.tag else ""
    )
    common.write_results(stem, data, table(data), common.RESULTS)
    print(table(data))
    return 0


NAMES = {
    "greedy_after_cem": "greedy manager after CEM (evaluated)",
    "greedy_imitation": "greedy imitation manager",
    "oracle": "demonstration-subgoal oracle",
    "fixed_sequence": "demonstration subgoals, fixed order",
}


def table(data: dict) -> str:
    lines = [
        common.provenance_line(data),
        "",
        f"The run `{data['folder']}`'s employee (after its CEM) in the true env, "
        f"{data['subgoal_budget']} subgoals x {data['rollout_steps']} steps, guided by each "
        "manager below; the oracle names, at every proposal, the game's own demonstration "
        f"subgoal ({data.get('decomposition', 'llm')}, the imitation manager's targets) after "
        "the last one the inventory satisfies. "
        "Manager's loss: the oracle solves it, the greedy manager does not; employee's "
        "loss: the oracle fails too.",
        "",
        "| set | manager | success | by plan length | subgoal success | invalid-action rate |",
        "|---|---|---|---|---|---|",
    ]
    for set_name, row in data["rows"].items():
        for name, label in NAMES.items():
            m = row[name]
            buckets = ", ".join(
                f"{b}: {v['success']:.3f}" for b, v in m["by_plan_length"].items()
                if v.get("success") is not None
            )  # fmt: skip
            lines.append(f"| {set_name} ({row['games']}) | {label} | {m['success']:.3f} | "
                         f"{buckets} | {m['subgoal_success']:.3f} | "
                         f"{m['invalid_action_rate']:.3f} |")  # fmt: skip
    lines += ["", "| set | greedy manager | manager's loss | employee's loss (of which the "
              "greedy also fails) | greedy only | sign test oracle vs greedy: won / lost, p |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for set_name, row in data["rows"].items():
        for manager in ("greedy_after_cem", "greedy_imitation"):
            loss = row[f"losses_{manager}"]
            test = row[f"sign_test_oracle_vs_{manager}"]
            lines.append(f"| {set_name} | {NAMES[manager]} | {loss['manager_loss']:.3f} | "
                         f"{loss['employee_loss']:.3f} ({loss['employee_loss_greedy_fails']:.3f})"
                         f" | {loss['greedy_only']:.3f} | {sign_test_cell(test)} |")  # fmt: skip
    for set_name, row in data["rows"].items():
        lines.append(f"\n{set_name}: {row['subgoals_per_demonstration']:.2f} demonstration "
                     f"subgoals a game; {row['demonstrations_longer_than_budget']:.3f} of "
                     "the games have more than the subgoal budget.")  # fmt: skip
        if row.get("matches_stage") is not None:
            lines.append(f"The greedy row after CEM is the stage's own held-out figure "
                         f"({row['stage_figure']:.3f}): game for game "
                         f"{'the same' if row['matches_stage'] else 'NOT the same'}.")  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
