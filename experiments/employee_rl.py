"""Employee RL variants on one finished run: the `employee_cem` stage redone with other
options, everything it needs (data, autoencoder, latents, EWM, imitation employee)
shared, and each resulting employee played under the run's own manager.

    python experiments/employee_rl.py --run runs/cpu-llm-seed0-mrl-lr1e-4 --variants valid-steps

Why: on cpu seed 0 the employee's CEM lowered the employee (held-out Φ0 subgoal success
0.852 -> 0.818, success in its own EWM rollouts 0.81 -> 0.75) and the whole agent on
ADaPT's 200 games (0.545 with the imitation employee, 0.435 after CEM). Each variant
changes one thing, to find out which part of the CEM does the harm.

Each variant is a run folder `<run>-erl-<variant>` whose data and upstream stages are links
to the run's, so only `employee_cem` trains. Rows: the stage's held-out greedy subgoal
success in the true env before and after, its EWM success over the first and last
iteration, and the whole agent (the run's manager after CEM, greedy, the preset's acting
options) on ADaPT's 200 games with the same key, each row paired with the imitation
employee by an exact two-sided sign test.

Writes `experiments/results/employee_rl_<preset>_seed<k>[_<tag>].{json,md}`.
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
LINKED = ("data", "autoencoder", "latents", "ewm", "employee")

# Each variant: (what it tests, changes to the employee's CEMConfig).
VARIANTS = {
    "preset": ("the preset as it is", {}),
    "valid-steps": ("a success teaches only its valid steps (not the failed actions it "
                    "recovered from)", {"learn_invalid_steps": False}),
    "true-env": ("rollouts in the true env's rules instead of the EWM (a diagnostic: what "
                 "the EWM's errors cost)", {"world_model": "true_env"}),
    "kept0": ("kept failures weigh 0 (successes alone are learnt)",
              {"kept_failure_weight": 0.0}),
    "no-explore": ("no random actions in the rollouts (exploration 0, not 0.1)",
                   {"exploration": 0.0}),
    "nll": ("the CEM step on the NLL alone, not the imitation objective",
            {"imitation_loss": False}),
    "lr1e-5": ("a tenth of the learning rate (1e-5, not 1e-4)", {"learning_rate": 1e-5}),
    "replay-early": ("replay from 256 buffered tuples, not 4,096 (the paper's 256 rollouts "
                     "an iteration fill 4,096 in two; the preset's 64 take ~40)",
                     {"replay_after": 256}),
    "clean": ("valid steps only, no random actions, kept failures at 0: only what "
              "succeeded, as the employee did it", {"learn_invalid_steps": False,
              "exploration": 0.0, "kept_failure_weight": 0.0}),
    "demos": ("the control: the same CEM steps, every batch drawn from the imitation "
              "employee's own train rows instead of its rollouts (does the update itself "
              "harm?)", {"demonstration_share": 1.0}),
    "demos-half": ("half of every batch from the imitation rows, half from the rollouts "
                   "(a regulariser towards imitation)", {"demonstration_share": 0.5}),
}  # fmt: skip


def variant_budget(budget, variant: str):
    part = budget.employee_cem
    cem = dataclasses.replace(part.cem, **VARIANTS[variant][1])
    return dataclasses.replace(budget, employee_cem=dataclasses.replace(part, cem=cem))


def variant_folder(run: str, variant: str) -> str:
    """`<run>-erl-<variant>`: links to the run's data and the stages employee_cem needs."""
    from common import linked_folder

    return linked_folder(run, f"erl-{variant}", LINKED)


def stage_figures(metrics: dict) -> dict:
    """The employee_cem stage's own before / after figures."""
    before, after = metrics["heldout_true_env_before"], metrics["heldout_true_env_after"]
    first, last = metrics.get("ewm_success_first_last", (None, None))
    return {
        "heldout_before": before["subgoal_success"],
        "heldout_after": after["subgoal_success"],
        "heldout_invalid_before": before["invalid_rate"],
        "heldout_invalid_after": after["invalid_rate"],
        "starts": before["starts"],
        "ewm_first": first,
        "ewm_last": last,
        "iterations": metrics["iterations"],
    }


def table(rows: dict, run: str) -> str:
    from manager_rl import sign_test_cell

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    lines = [
        f"Employee RL variants on `{run}` (only `employee_cem` redone), each employee under "
        "the run's manager after CEM",
        "",
        "| variant | what | held-out Φ0 subgoal success, before -> after | held-out "
        "invalid rate, before -> after | success in the rollouts' world, first -> last "
        "iteration | ADaPT 200, whole agent | sign test vs the imitation employee: won / "
        "lost, p | wall |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        test = sign_test_cell(r.get("sign_test"))
        wall = r.get("wall_s")
        lines.append(
            f"| {name} | {r['about']} | {f(r.get('heldout_before'))} -> "
            f"{f(r.get('heldout_after'))} | {f(r.get('heldout_invalid_before'))} -> "
            f"{f(r.get('heldout_invalid_after'))} | {f(r.get('ewm_first'))} -> "
            f"{f(r.get('ewm_last'))} | {f(r['success'])} | {test} "
            f"| {'-' if wall is None else f'{wall / 60:.1f} min'} |"
        )
    lines += [
        "",
        "Held-out: greedy employee, true env, the stage's held-out Φ0 starts. The world of "
        "the rollouts is the EWM except in `true-env`. ADaPT: greedy manager and employee, "
        "the same evaluation key for every row; the sign test is exact over the games whose "
        "outcome differs.",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    from common import add_variant_arguments

    add_variant_arguments(parser, VARIANTS, "a finished run whose agent loads")
    args = parser.parse_args(argv)
    from employee_budget import play_adapt
    from manager_rl import sign_test

    from scope_jax.pipeline.stages import run_stages
    from scope_jax.pipeline.trained import load_run, stage_outputs
    from scope_jax.provenance import provenance

    made_by = provenance()
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    began = time.perf_counter()
    run = load_run(args.run)
    budget, seed = run.budget, run.identity["seed"]
    stage = run_stages(run.config, run.dataset, run.folder, seed, budget, ("employee_cem",),
                       progress=False)["employee_cem"]  # fmt: skip
    employees = {
        "imitation (the run's)": (None, stage_outputs(run, "employee"), None),
        "run": (None, run.agent.employee, None),
    }
    about = {"imitation (the run's)": "no employee CEM", "run": "the run's own employee CEM"}
    figures = {"run": {**stage_figures(stage.metrics), "wall_s": stage.wall_s}}
    for variant in args.variants:
        folder = variant_folder(args.run, variant)
        done = run_stages(run.config, run.dataset, folder, seed, variant_budget(budget, variant),
                          ("employee_cem",), progress=not args.quiet)["employee_cem"]  # fmt: skip
        employees[variant] = (None, done.outputs, None)
        about[variant] = VARIANTS[variant][0]
        figures[variant] = {**stage_figures(done.metrics), "wall_s": done.wall_s}
        print(f"{variant}: held-out {figures[variant]['heldout_before']:.3f} -> "
              f"{figures[variant]['heldout_after']:.3f}", flush=True)  # fmt: skip
    played = play_adapt(run, employees)
    if played is None:
        parser.error("ADaPT's task file is not where the evaluation stage looks for it")
    rows = {}
    base = played["imitation (the run's)"]["solved"]
    for name, r in played.items():
        row = {"about": about[name], **figures.get(name, {}), "success": r["success"],
               "subgoal_success": r["subgoal_success"],
               "invalid_action_rate": r["invalid_action_rate"], "solved": r["solved"]}  # fmt: skip
        if name != "imitation (the run's)":
            row["sign_test"] = sign_test(base, r["solved"])
        rows[name] = row
    command = "python experiments/employee_rl.py " + " ".join(
        map(shlex.quote, argv if argv is not None else sys.argv[1:])
    )
    data = {"command": command, "started": started, "run": run.identity, "rows": rows,
            "provenance": made_by, "wall_s": time.perf_counter() - began}  # fmt: skip
    os.makedirs(args.results, exist_ok=True)
    stem = os.path.join(
        args.results, f"employee_rl_{run.identity['preset']}_seed{run.identity['seed']}"
    )
    stem += f"_{args.tag}" if args.tag else ""
    with open(stem + ".json", "w") as fp:
        json.dump(data, fp, indent=2, sort_keys=True)
        fp.write("\n")
    text = table(rows, args.run)
    with open(stem + ".md", "w") as fp:
        fp.write(
            f"Command: `{command}` (started {started}; commit {made_by.get('commit')}, dirty "
            f"{made_by.get('dirty')}; {data['wall_s'] / 60:.1f} min)\n\n{text}\n"
        )
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
