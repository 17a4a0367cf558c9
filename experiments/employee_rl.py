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

The `recovery-*` variants test the stall trace's diagnosis (`stall_trace.py`: the agent's
short-plan losses are the employee missing subgoals a few planner steps away, from states
off its demonstrations): a share of the CEM's starts is where the imitation employee misses
on train games (`starts.recovery_starts`). Their own measure is the extra column: each
employee's greedy subgoal success in the true env from where the imitation employee gets
stuck on held-out games (`--recovery-games`). `--test-games N` plays the run's test games
too, each set split by planner-plan length. With no `--variants` the rows are the run's
two employees alone: whether its own employee CEM lifts the agent over its imitation
employee.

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

import jax
import numpy as np

from scope_jax.evaluation.reports import PLAN_BUCKET_NAMES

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
    # The stall trace (stall_trace.py) found the agent's short-plan losses to be the
    # employee missing subgoals a few planner steps away from states off its
    # demonstrations; Φ0 holds none of those states.
    "recovery-0.25": ("a quarter of the starts where the imitation employee misses a "
                      "subgoal on train games (the demonstration-subgoal oracle guiding it "
                      "in the EWM), the rest Φ0", {}, {"recovery_share": 0.25}),
    "recovery-0.5": ("half of the starts where the imitation employee misses a subgoal on "
                     "train games, half Φ0", {}, {"recovery_share": 0.5}),
}  # fmt: skip


def variant_budget(budget, variant: str):
    """`budget` with the variant's changes: to the employee's CEMConfig, and (a third
    entry) to the `employee_cem` part's own fields."""
    part = budget.employee_cem
    _, cem_changes, *part_changes = VARIANTS[variant]
    cem = dataclasses.replace(part.cem, **cem_changes)
    part = dataclasses.replace(part, cem=cem, **(part_changes[0] if part_changes else {}))
    return dataclasses.replace(budget, employee_cem=part)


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
        "train_starts": metrics.get("train_starts"),
        "recovery": metrics.get("recovery"),
    }


def table(rows: dict, run: str, sets: list[str], found_heldout: dict | None = None,
          checks: dict | None = None) -> str:  # fmt: skip
    """The result file's text; `checks`: {set: whether the `run` row repeated the
    evaluation stage's outcomes (None: not checked)}."""
    from manager_rl import sign_test_cell

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    def split(by):
        cells = {b: by.get(b) for b in PLAN_BUCKET_NAMES}
        return ", ".join(f"{b}: {f(c['success']) if c else '-'}" for b, c in cells.items())

    header = ("| variant | what | held-out Φ0 subgoal success, before -> after | held-out "
              "invalid rate, before -> after | success in the rollouts' world, first -> last "
              "iteration | held-out recovery starts: subgoal success |")  # fmt: skip
    rule = "|---|---|---|---|---|---|"
    for name in sets:
        header += (
            f" {SET_NAMES[name]}: success (by plan length) | sign test vs "
            "imitation: won / lost, p |"
        )
        rule += "---|---|"
    redone = set(rows) - {"imitation (the run's)", "run"}
    lines = [
        f"Employee RL variants on `{run}` (only `employee_cem` redone), each employee under "
        "the run's manager after CEM"
        if redone
        else f"The employees of `{run}` (nothing redone): its imitation employee and its "
        "own CEM employee, each under the run's manager after CEM",
        "",
        header + " wall |",
        rule + "---|",
    ]
    for name, r in rows.items():
        wall = r.get("wall_s")
        line = (f"| {name} | {r['about']} | {f(r.get('heldout_before'))} -> "
                f"{f(r.get('heldout_after'))} | {f(r.get('heldout_invalid_before'))} -> "
                f"{f(r.get('heldout_invalid_after'))} | {f(r.get('ewm_first'))} -> "
                f"{f(r.get('ewm_last'))} | {f(r.get('recovery_success'))} |")  # fmt: skip
        for set_name in sets:
            played = r["sets"][set_name]
            line += (f" {f(played['success'])} ({split(played['success_by_plan_length'])}) | "
                     f"{sign_test_cell(played.get('sign_test'))} |")  # fmt: skip
        lines.append(line + f" {'-' if wall is None else f'{wall / 60:.1f} min'} |")
    for name, r in rows.items():
        found = r.get("recovery")
        if found:
            lines += ["", f"`{name}`'s recovery starts: on {found['games']} train games the "
                      "oracle-guided imitation employee in the EWM won "
                      f"{found['oracle_success']:.3f} and missed {found['missed']} of its "
                      f"{found['proposals']} proposals; "
                      f"{r['train_starts']} starts in all."]  # fmt: skip
    lines += [
        "",
        "Held-out: greedy employee, true env, the stage's held-out Φ0 starts. The world of "
        "the rollouts is the EWM except in `true-env`. Games: greedy manager and employee "
        "with the preset's acting options, the evaluation stage's key for every row (the "
        "run's own employee repeats the evaluation game for game where marked below); the "
        "sign test is exact and two-sided over the games whose outcome differs.",
    ]
    if found_heldout:
        lines.append(
            f"- Held-out recovery starts: on {found_heldout['games']} held-out games the "
            "oracle-guided imitation employee in the EWM won "
            f"{found_heldout['oracle_success']:.3f} and missed {found_heldout['missed']} of "
            f"its {found_heldout['proposals']} proposals; each employee is measured greedy "
            "from those misses in the true env (the imitation employee's figure is not 0: "
            "the EWM is not the world, and the retry samples). The CEM's own rollouts (the "
            "imitation employee sampling and exploring in the EWM) reach "
            f"{found_heldout.get('cem_rollout_success', float('nan')):.3f} of them: what "
            "the CEM has to learn from there."
        )
    for set_name, same in (checks or {}).items():
        if same is not None:
            lines.append(f"- {SET_NAMES[set_name]}: the `run` row repeats the evaluation "
                         f"stage's games: {'yes' if same else 'NO'}.")  # fmt: skip
    return "\n".join(lines)


def recovery_figures(run, employees: dict, n_games: int) -> dict:
    """Where the imitation employee gets stuck on held-out games: `starts.recovery_starts`
    on `n_games` held-out demonstrations (the oracle guiding the imitation employee in the
    EWM, as the option finds its train starts), and each employee's greedy subgoal success
    from those starts in the true env ({"found": figures, name: figures}). The mechanism's
    own measure: does an employee learn to get out of such states?"""
    from scope_jax import keys
    from scope_jax.agents import cem
    from scope_jax.pipeline import employee_cem
    from scope_jax.pipeline.budget import HELDOUT
    from scope_jax.pipeline.setup import agent_params, rollout_models, rollout_width
    from scope_jax.pipeline.starts import (
        employee_subgoal_success,
        recovery_games,
        recovery_starts,
    )
    from scope_jax.pipeline.trained import stage_inputs
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    _, ctx, inputs = stage_inputs(run.folder, employee_cem)
    world, tables, budget = default_world(), default_tokenizer().tables, run.budget
    seed = ctx.seed_for("employee_rl", keys.HELDOUT)
    games = recovery_games(run.dataset, world, n_games, seed, HELDOUT)[1]
    models = rollout_models(run.config, rollout_width(run.config, games.commands))
    agent = agent_params(inputs["autoencoder"], inputs["ewm"]["params"], inputs["latents"],
                         employee=inputs["employee"])  # fmt: skip
    config = employee_cem.cem_config(budget, inputs)
    found, figures = recovery_starts(
        run.dataset, models, agent, world, tables, config, budget, n_games, seed,
        ctx.key_for("employee_rl", keys.HELDOUT), HELDOUT,
    )  # fmt: skip
    # What the CEM has to learn from there: its own rollouts' success from those starts
    # (the imitation employee sampling, exploring, in the EWM), one episode a start.
    rollout_keys = jax.random.split(ctx.key_for("employee_rl", "cem_rollouts"),
                                    int(found.goal.shape[0]))  # fmt: skip
    episodes = jax.jit(jax.vmap(lambda k, b: cem.employee_episode(
        models, world, tables, config, agent, k, b)))(rollout_keys, found)  # fmt: skip
    figures["cem_rollout_success"] = float(np.asarray(episodes.reached).mean())
    out = {"found": figures}
    key = ctx.key_for("employee_rl", keys.MEASURE)
    for name, params in employees.items():
        out[name] = employee_subgoal_success(models, agent.replace(employee=params), tables,
                                             world, found, key, budget.rollout_steps,
                                             budget.sampled_retry)  # fmt: skip
    return out


SET_NAMES = {"adapt": "ADaPT 200", "test": "test games"}


def repeats_evaluation(run_folder: str, set_name: str, solved: str) -> bool | None:
    """Whether per-game outcomes `solved` are the evaluation stage's first games of the set
    (None where the stage wrote no game rows)."""
    path = os.path.join(run_folder, "evaluation", f"{set_name}_games.jsonl")
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        outcomes = "".join("1" if json.loads(line)["success"] else "0" for line in fp)
    return outcomes[: len(solved)] == solved


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    from common import add_variant_arguments, play_sets, run_made_by

    add_variant_arguments(
        parser, VARIANTS, "a finished run whose agent loads", base_rows_alone=True
    )  # the imitation and run rows are a result
    parser.add_argument("--recovery-games", type=int, default=256,
                        help="held-out games to find the imitation employee's misses on, "
                        "each employee measured from them (0: not measured)")  # fmt: skip
    parser.add_argument("--test-games", type=int, default=0,
                        help="also play the first N of the run's test games (0: ADaPT's 200 "
                        "only)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.test_games < 0:
        parser.error(f"--test-games must be >= 0, got {args.test_games}")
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
    employees = {"imitation (the run's)": stage_outputs(run, "employee"),
                 "run": run.agent.employee}  # fmt: skip
    about = {"imitation (the run's)": "no employee CEM", "run": "the run's own employee CEM"}
    figures = {"run": {**stage_figures(stage.metrics), "wall_s": stage.wall_s}}
    for variant in args.variants:
        folder = variant_folder(args.run, variant)
        done = run_stages(run.config, run.dataset, folder, seed, variant_budget(budget, variant),
                          ("employee_cem",), progress=not args.quiet)["employee_cem"]  # fmt: skip
        employees[variant] = done.outputs
        about[variant] = VARIANTS[variant][0]
        figures[variant] = {**stage_figures(done.metrics), "wall_s": done.wall_s}
        print(f"{variant}: held-out {figures[variant]['heldout_before']:.3f} -> "
              f"{figures[variant]['heldout_after']:.3f}", flush=True)  # fmt: skip
    recovery = None
    if args.recovery_games > 0:
        recovery = recovery_figures(run, employees, args.recovery_games)
        for name in employees:
            figures.setdefault(name, {})["recovery_success"] = recovery[name]["subgoal_success"]
    played = play_sets(run, employees, args.test_games)
    if "adapt" not in played:
        parser.error("ADaPT's task file is not where the evaluation stage looks for it")
    rows = {name: {"about": about[name], **figures.get(name, {}), "sets": {}}
            for name in employees}  # fmt: skip
    checks = {}
    for set_name, by_name in played.items():
        base = by_name["imitation (the run's)"]["solved"]
        checks[set_name] = repeats_evaluation(args.run, set_name, by_name["run"]["solved"])
        for name, r in by_name.items():
            if name != "imitation (the run's)":
                r["sign_test"] = sign_test(base, r["solved"])
            rows[name]["sets"][set_name] = r
    command = "python experiments/employee_rl.py " + " ".join(
        map(shlex.quote, argv if argv is not None else sys.argv[1:])
    )
    data = {"command": command, "started": started, "run": run.identity, "rows": rows,
            "repeats_evaluation": checks, "provenance": made_by,
            "run_made_by": run_made_by(args.run),
            "heldout_recovery_starts": None if recovery is None else recovery["found"],
            "wall_s": time.perf_counter() - began}  # fmt: skip
    os.makedirs(args.results, exist_ok=True)
    stem = os.path.join(
        args.results, f"employee_rl_{run.identity['preset']}_seed{run.identity['seed']}"
    )
    stem += f"_{args.tag}" if args.tag else ""
    with open(stem + ".json", "w") as fp:
        json.dump(data, fp, indent=2, sort_keys=True)
        fp.write("\n")
    text = table(rows, args.run, list(played), None if recovery is None else recovery["found"],
                 checks)  # fmt: skip
    with open(stem + ".md", "w") as fp:
        fp.write(
            f"Command: `{command}` (started {started}; commit {made_by.get('commit')}, dirty "
            f"{made_by.get('dirty')}; {data['wall_s'] / 60:.1f} min)\n\n{text}\n"
        )
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
