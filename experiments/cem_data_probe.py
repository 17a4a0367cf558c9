"""What the employee's CEM learns from, taken apart: the same CEM steps fed with other data.

    python experiments/cem_data_probe.py --run runs/cpu-llm-seed0-mrl-lr1e-4 --arms own random-own

Why: on cpu seed 0 every variant of the employee's CEM played worse under the run's manager
than the imitation employee it started from (`employee_rl.py`). This asks whether the update
itself harms (its small batches, its fresh Adam, the imitation loss at 1e-4) or the data it
is fed. Each arm runs the preset's CEM iteration (the employee_cem stage's starts, options
and iteration count) from the imitation employee and changes only where the batches come
from:

* `own`: the preset (its rollouts' successes, and the 15% kept failures);
* `random-own`: as many of its rollouts taught, but chosen at random instead of by success
  (success relabelled by a random permutation): what the success filter adds;
* `demos-all`: every batch from demonstrations, the whole train split (152K rows, of which
  the imitation employee saw its budget's 60K), `CEMConfig.demonstration_share` = 1;
* `mix-all`: half of every batch from those demonstrations, half from the rollouts.

(`employee_rl.py`'s `demos` / `demos-half` are the same with the imitation employee's own
60K rows, inside the stage.)  Rows: held-out Φ0 subgoal success (greedy, true env) before
and after, the EWM rollouts' success over the first and last iterations, and the employee
under the run's manager on ADaPT's 200 games, paired with the imitation employee by an
exact sign test.  Writes `experiments/results/cem_data_probe_<preset>_seed<k>.{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ARMS = {
    "own": "the preset: its rollouts' successes (and kept failures)",
    "random-own": "as many rollouts taught, chosen at random (no success filter)",
    "demos-all": "every batch from demonstrations (the whole train split)",
    "mix-all": "half of every batch from demonstrations, half from the rollouts",
}
SHARE = {"own": 0.0, "random-own": 0.0, "demos-all": 1.0, "mix-all": 0.5}


def run_arm(arm, run, preset_cem, agent, models, world, tables, starts, held, demos,
            progress=True):  # fmt: skip
    """(employee parameters after the arm's CEM, per-iteration EWM success, held-out after)."""
    import jax
    from tqdm.auto import tqdm

    from scope_jax import keys
    from scope_jax.agents import cem
    from scope_jax.pipeline.starts import employee_subgoal_success

    budget, seed = run.budget, run.identity["seed"]
    config = dataclasses.replace(preset_cem, demonstration_share=SHARE[arm])
    init, iteration = cem.make_iteration(models, world, tables, config, "employee")

    def step(state, key, starts, demos):
        k_pick, k_roll, k_learn, k_relabel = jax.random.split(key, 4)
        pick = jax.random.randint(k_pick, (config.n_rollouts,), 0, starts.goal.shape[0])
        batch = jax.tree.map(lambda x: x[pick], starts)
        success, learnt, tuples_fn, metrics = iteration.collect(
            agent.replace(employee=state.ema), k_roll, batch
        )
        if arm == "random-own":  # the same number of rollouts taught, none chosen by success
            success = jax.random.permutation(k_relabel, success)
        state, _ = iteration.learn(state, agent, k_learn, success, learnt, tuples_fn,
                                   demos if config.demonstration_share else None)  # fmt: skip
        return state, metrics["success"]

    step = jax.jit(step)
    state = init(agent.employee)
    base = keys.key_for(seed, "cem_data_probe", keys.CEM_ITERATIONS)
    curve = []
    for i in tqdm(range(budget.employee_cem.iterations), desc=arm, disable=not progress):
        state, success = step(state, jax.random.fold_in(base, i), starts, demos)
        curve.append(float(success))
    after = employee_subgoal_success(
        models, agent.replace(employee=state.ema), tables, world, held,
        keys.key_for(seed, "employee_cem", keys.MEASURE), budget.rollout_steps,
        budget.sampled_retry,
    )  # fmt: skip
    return state.ema, curve, after


def table(rows: dict, run: str) -> str:
    from manager_rl import sign_test_cell

    lines = [
        f"The employee's CEM fed with other data, on `{run}` (the preset's iterations and "
        "options; only the batches' source differs)",
        "",
        "| arm | what | held-out Φ0 subgoal success, before -> after | EWM rollouts' success, "
        "first / last 5 iterations | ADaPT (the run's manager) | sign test vs imitation: "
        "won / lost, p |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        ewm = held = "-"  # the imitation row has no CEM
        if r.get("heldout_after") is not None:
            ewm = f"{r['ewm_first5']:.3f} / {r['ewm_last5']:.3f}"
            held = f"{r['heldout_before']:.3f} -> {r['heldout_after']:.3f}"
        lines.append(f"| {name} | {r['about']} | {held} | {ewm} | {r['success']:.3f} | "
                     f"{sign_test_cell(r.get('sign_test'))} |")  # fmt: skip
    lines += ["", "Greedy manager and employee with the preset's acting options; the same "
              "evaluation key for every row; the sign test is exact and two-sided over the "
              "games whose outcome differs."]  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished run whose agent loads")
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    parser.add_argument("--tag", default="", help="appended to the result files' name")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    import numpy as np
    from common import now, provenance, provenance_line, write_results
    from employee_budget import play_adapt
    from manager_rl import sign_test

    from scope_jax import keys
    from scope_jax.pipeline.cem_loop import imitation_tuples
    from scope_jax.pipeline.employee import employee_data
    from scope_jax.pipeline.employee_cem import cem_config
    from scope_jax.pipeline.setup import agent_params, rollout_models, rollout_width
    from scope_jax.pipeline.starts import (
        employee_starts,
        employee_subgoal_success,
        heldout_employee_starts,
        phi0_starts,
    )
    from scope_jax.pipeline.trained import load_run, stage_outputs
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    started, began = now(), time.perf_counter()
    run = load_run(args.run)
    budget, seed = run.budget, run.identity["seed"]
    world, tables = default_world(), default_tokenizer().tables
    imitation = stage_outputs(run, "employee")
    cache, ewm = stage_outputs(run, "latents"), stage_outputs(run, "ewm")
    agent = agent_params(stage_outputs(run, "autoencoder"), ewm["params"], cache,
                         employee=imitation)  # fmt: skip
    preset_cem = cem_config(budget, {"ewm": ewm})
    starts = employee_starts(phi0_starts(
        run.dataset, world, budget.employee_cem.starts,
        keys.seed_for(seed, "employee_cem", keys.TRAIN), "train", budget.decomposition,
        exclude_held=True))  # fmt: skip
    held = heldout_employee_starts(run.dataset, world, seed, budget)
    config = run.config.employee
    train = employee_data(cache, "train", config.max_commands, config.max_len)
    widths = (starts.commands, held.commands, train["commands"].ids)
    models = rollout_models(run.config, rollout_width(run.config, *widths))
    demos = imitation_tuples(train, models.max_commands)  # the whole train split
    n_demos = int(demos.weight.shape[0])
    before = employee_subgoal_success(
        models, agent, tables, world, held, keys.key_for(seed, "employee_cem", keys.MEASURE),
        budget.rollout_steps, budget.sampled_retry)["subgoal_success"]  # fmt: skip
    employees = {"imitation": (None, imitation, None)}
    rows = {"imitation": {"about": "the run's imitation employee, no CEM"}}
    for arm in args.arms:
        t0 = time.perf_counter()
        params, curve, after = run_arm(arm, run, preset_cem, agent, models, world, tables,
                                       starts, held, demos, not args.quiet)  # fmt: skip
        employees[arm] = (None, params, None)
        rows[arm] = {"about": ARMS[arm], "heldout_before": before,
                     "heldout_after": after["subgoal_success"],
                     "ewm_first5": float(np.mean(curve[:5])),
                     "ewm_last5": float(np.mean(curve[-5:])), "ewm_success": curve,
                     "wall_s": time.perf_counter() - t0}  # fmt: skip
        print(f"{arm}: held-out {before:.3f} -> {after['subgoal_success']:.3f}", flush=True)
    played = play_adapt(run, employees)
    if played is None:
        parser.error("ADaPT's task file is not where the evaluation stage looks for it")
    for name, r in played.items():
        rows[name] |= {key: r[key] for key in ("success", "subgoal_success",
                                               "invalid_action_rate", "solved")}  # fmt: skip
        if name != "imitation":
            rows[name]["sign_test"] = sign_test(played["imitation"]["solved"], r["solved"])
    data = {**provenance(argv, started, began, run.identity["preset"]), "run": run.identity,
            "train_rows": n_demos, "rows": rows}  # fmt: skip
    stem = f"cem_data_probe_{run.identity['preset']}_seed{seed}" + (f"_{args.tag}" if args.tag
                                                                     else "")  # fmt: skip
    write_results(stem, data, provenance_line(data) + "\n\n" + table(rows, args.run))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    sys.exit(main())
