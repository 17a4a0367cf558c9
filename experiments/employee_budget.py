"""The whole agent with imitation employees trained on more examples, the manager fixed.

    python experiments/employee_budget.py --run runs/cpu-llm-seed0-mrl-lr1e-4 --examples 120000

For a finished run whose agent loads with today's presets (`--run`), each `--examples N`
trains the imitation employee on N examples in a folder `<run>-emp<N>` (its data,
autoencoder, latents and EWM are links to the run's; nothing else is trained), with
every other option of the preset's `employee` stage as it is. Each employee is then put
under the run's own manager (after its CEM) and played on ADaPT's 200 games in the true
env, as the evaluation stage plays them, beside the run's employee after CEM and its
imitation employee. All on the same games and keys; each row's per-game outcomes are
compared with the run's imitation employee by an exact two-sided sign test.

Writes `experiments/results/employee_budget_<preset>_seed<k>.{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shlex
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
LINKED = ("data", "autoencoder", "latents", "ewm")


def employee_folder(run: str, examples: int) -> str:
    """`<run>-emp<N>`: links to the run's data and the stages the employee needs."""
    from common import linked_folder

    return linked_folder(run, f"emp{examples}", LINKED)


def table(rows: dict, run: str) -> str:
    from manager_rl import sign_test_cell

    lines = [
        f"The agent of `{run}` (its manager after CEM) with other employees, ADaPT's 200 "
        "games, true env",
        "",
        "| employee | imitation examples | success | sign test against the imitation "
        "employee: won / lost, p | subgoal success | invalid-action rate | employee: "
        "held-out Φ exact match | employee: Φ0 subgoal success (greedy) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        test = sign_test_cell(r.get("sign_test"))
        exact = r.get("heldout_exact_match")
        phi0 = r.get("phi0_subgoal_success_greedy")
        lines.append(
            f"| {name} | {r['examples']} | {r['success']:.3f} | {test} "
            f"| {r['subgoal_success']:.3f} | {r['invalid_action_rate']:.3f} "
            f"| {'-' if exact is None else f'{exact:.3f}'} "
            f"| {'-' if phi0 is None else f'{phi0:.3f}'} |"
        )
    lines += [
        "",
        "Greedy manager and employee with the preset's acting options (sampled retry, "
        "redrawn proposals); the same evaluation key for every row.",
    ]
    return "\n".join(lines)


def play_adapt(run, employees: dict) -> dict | None:
    """Each employee of `employees` ({name: (examples, params, stage metrics or None)})
    under `run`'s manager on ADaPT's 200 games, as the evaluation stage plays them, with
    its evaluation key (`common.play_sets`): {name: row}. None when ADaPT's file is not
    found."""
    from common import play_sets

    played = play_sets(run, {name: params for name, (_, params, _) in employees.items()}, 0)
    if "adapt" not in played:
        return None
    rows = {}
    for name, (examples, _, metrics) in employees.items():
        r = played["adapt"][name]
        rows[name] = {
            "examples": examples,
            **{k: r[k] for k in ("success", "subgoal_success", "invalid_action_rate", "solved")},
            "heldout_exact_match": (metrics or {}).get("heldout_phi", {}).get("exact_match"),
            "phi0_subgoal_success_greedy": (metrics or {})
            .get("employee_greedy", {})
            .get("subgoal_success"),
        }
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished run whose agent loads")
    parser.add_argument("--examples", type=int, nargs="+", required=True)
    parser.add_argument("--results", default=RESULTS)
    args = parser.parse_args(argv)
    if any(n < 1 for n in args.examples):
        parser.error(f"--examples must all be >= 1, got {args.examples}")
    from manager_rl import sign_test

    from scope_jax.pipeline.stages import run_stages
    from scope_jax.pipeline.trained import load_run, stage_outputs
    from scope_jax.provenance import provenance

    made_by = provenance()
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    began = time.perf_counter()
    run = load_run(args.run)
    budget = run.budget
    employees = {
        "after CEM (the run's)": (budget.employee.examples, run.agent.employee, None),
        "imitation (the run's)": (
            budget.employee.examples,
            stage_outputs(run, "employee"),
            run_stages(
                run.config,
                run.dataset,
                run.folder,
                run.identity["seed"],
                budget,
                ("employee",),
                progress=False,
            )["employee"].metrics,  # fmt: skip
        ),
    }
    for n in args.examples:
        changed = dataclasses.replace(
            budget, employee=dataclasses.replace(budget.employee, examples=n)
        )
        folder = employee_folder(args.run, n)
        done = run_stages(run.config, run.dataset, folder, run.identity["seed"], changed,
                          ("employee",), progress=True)["employee"]  # fmt: skip
        # The split may hold fewer examples than asked for: the stage uses them all.
        used = done.metrics.get("train_examples", n)
        employees[f"imitation, {used} examples"] = (used, done.outputs, done.metrics)
    rows = play_adapt(run, employees)
    if rows is None:
        parser.error("ADaPT's task file is not where the evaluation stage looks for it")
    base = rows["imitation (the run's)"]["solved"]
    for name, r in rows.items():
        if name != "imitation (the run's)":
            r["sign_test"] = sign_test(base, r["solved"])
        print(f"{name}: {r['success']:.3f}", flush=True)
    command = "python experiments/employee_budget.py " + " ".join(
        map(shlex.quote, argv if argv is not None else sys.argv[1:])
    )
    data = {"command": command, "started": started, "run": run.identity, "rows": rows,
            "provenance": made_by, "wall_s": time.perf_counter() - began}  # fmt: skip
    os.makedirs(args.results, exist_ok=True)
    stem = os.path.join(
        args.results, f"employee_budget_{run.identity['preset']}_seed{run.identity['seed']}"
    )
    with open(stem + ".json", "w") as fp:
        json.dump(data, fp, indent=2, sort_keys=True)
        fp.write("\n")
    with open(stem + ".md", "w") as fp:
        fp.write(
            f"Command: `{command}` (started {started}; commit {made_by.get('commit')}, dirty "
            f"{made_by.get('dirty')}; {data['wall_s'] / 60:.1f} min)\n\n{table(rows, args.run)}\n"
        )
    print(table(rows, args.run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
