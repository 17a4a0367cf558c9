"""What the manager's CEM step does to the imitation manager, taken apart on one rollout batch.

    python experiments/cem_drift_probe.py --run runs/quick-llm-seed0 --arms own demos half

Why: on cpu seed 0 every manager-CEM variant that moved decisions (1e-3) lowered held-out
success, even with the rollouts in the true env (`manager_rl.py`), while the same steps
fed the imitation manager's own train rows did not. This asks what the step does to the
policy: one batch of rollouts is collected once (the run's MWM, the manager_cem stage's
options; `--rollouts greedy`: the greedy manager without exploration, so the successes
teach exactly what it already proposes) and the stage's learning step
(`cem.make_iteration(...).learn`: kept failures, buffer, 10 Adam steps, EMA) is called
`--repeats` times on it, as 20 iterations would, with each arm's batches:

* `own`: the rollouts' weighted tuples (the method);
* `demos`: every row from the imitation manager's train rows (`demonstration_share` 1);
* `half`: half of every batch from those rows (`demonstration_share` 0.5).

Measured after 0, 1/4, 1/2 and all of the repeats, on the EMA the stage would return,
greedy decoding throughout: how many of the rollouts' taught tuples it reproduces, its
exact match on the held-out and the train demonstration rows, and the whole agent's
held-out ultimate success in the true env (the stage's held-out games). Writes
`experiments/results/cem_drift_probe_<preset>_seed<k>[_tag].{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time

import common
from manager_rl import sign_test

ARMS = {
    "own": 0.0,  # demonstration_share of the arm's batches
    "demos": 1.0,
    "half": 0.5,
}
ABOUT = {
    "own": "the rollouts' weighted tuples (the method)",
    "demos": "the imitation manager's train rows only",
    "half": "half rollouts' tuples, half train rows",
}


def greedy_exact_match(models, agent, params, tuples, limit: int) -> float:
    """Share of `tuples` (their first `limit`, weight > 0) whose tokens the greedy manager
    with `params` decodes from their inputs, compared as training compares them (the
    content and its EOS)."""
    import jax
    import numpy as np

    from scope_jax.models.text import decoder_targets

    keep = np.nonzero(np.asarray(tuples.weight) > 0)[0][:limit]
    rows = jax.tree.map(lambda x: x[keep], tuples)
    decoded = models.manager.greedy(params, rows.inputs(agent.command_latents))
    target, mask = decoder_targets(rows.tokens)
    got, _ = decoder_targets(decoded)
    same = np.all((np.asarray(got) == np.asarray(target)) | ~np.asarray(mask), -1)
    return float(same.mean())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    parser.add_argument("--rollouts", choices=("greedy", "preset"), default="greedy",
                        help="greedy: the greedy manager without exploration; preset: the "
                             "stage's sampled, exploring manager")  # fmt: skip
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument(
        "--repeats",
        type=int,
        default=20,
        help="learning steps (each: 10 Adam steps and the EMA) on the batch",
    )
    parser.add_argument("--n-rollouts", type=int, default=128)
    parser.add_argument("--games", type=int, default=256, help="held-out true-env games")
    parser.add_argument("--rows", type=int, default=2000, help="demonstration rows measured")
    parser.add_argument("--tag", default="")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.n_rollouts < 1 or args.games < 1 or args.rows < 1:
        parser.error("--repeats, --n-rollouts, --games and --rows must be >= 1")
    import jax
    import numpy as np

    from scope_jax import keys
    from scope_jax.agents import cem
    from scope_jax.pipeline import manager_cem as stage
    from scope_jax.pipeline.budget import HELDOUT
    from scope_jax.pipeline.cem_loop import imitation_tuples
    from scope_jax.pipeline.manager import imitation_set, manager_data
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.pipeline.starts import heldout_games, hierarchical_success

    started, began = common.now(), time.perf_counter()
    loaded = common.load_agent(args.run, args.games, "manager")
    run, budget, world, tables = loaded.run, loaded.budget, loaded.world, loaded.tables
    agent, ctx, outputs, seed = loaded.agent, loaded.ctx, loaded.outputs, run.identity["seed"]
    c = run.config.manager
    lat = outputs["latents"]
    # The imitation stage's rows.
    train_rows = imitation_set(run.config, lat, world, budget, ctx.seed_for("manager"))
    demos = imitation_tuples(train_rows, c.max_commands)
    held_rows = manager_data(lat, HELDOUT, world, c.max_commands, c.max_len)
    held_demos = imitation_tuples(held_rows, c.max_commands)
    ctx_seed = ctx.seed_for(stage.NAME)
    starts = stage.train_starts(ctx, world, budget)
    games = heldout_games(run.dataset, world, seed, budget)
    width = rollout_width(run.config, starts.commands, games.commands, demos.commands,
                          held_demos.commands)  # fmt: skip
    models = rollout_models(run.config, width)
    base = stage.cem_config(budget, {"ewm": outputs["ewm"]})
    base = dataclasses.replace(base, learning_rate=args.learning_rate, n_rollouts=args.n_rollouts)
    if args.rollouts == "greedy":
        base = dataclasses.replace(base, greedy_rollout_manager=True, exploration=0.0)

    # One rollout batch for every arm: the tuples with unit weight on every active step,
    # re-weighted by each learning step as the iteration does.
    _, collector = cem.make_iteration(models, world, tables, base, "manager")
    pick = np.asarray(jax.random.randint(jax.random.key(ctx_seed), (args.n_rollouts,), 0,
                                         starts.goal.shape[0]))  # fmt: skip
    batch = jax.tree.map(lambda x: x[pick], starts)

    @jax.jit
    def collect(agent, key, batch):
        success, active, tuples_fn, metrics = collector.collect(agent, key, batch)
        return success, active, tuples_fn(active.astype(np.float32)), metrics

    success, active, every, roll = collect(agent, jax.random.key(ctx_seed + 1), batch)
    taught = every.replace(weight=cem.trajectory_weights(active, success).reshape(-1))
    print(f"rollouts: success {float(np.mean(success)):.3f}, taught tuples "
          f"{int(np.sum(np.asarray(taught.weight) > 0))}", flush=True)  # fmt: skip
    eval_key = ctx.key_for(stage.NAME, keys.MEASURE)

    def measure(params):
        acting = agent.replace(manager=params)
        true_env = hierarchical_success(models, acting, world, tables, games, eval_key, budget)
        return {
            "taught_reproduced": greedy_exact_match(models, agent, params, taught, args.rows),
            "heldout_demos_exact": greedy_exact_match(
                models, agent, params, held_demos, args.rows
            ),  # fmt: skip
            "train_demos_exact": greedy_exact_match(models, agent, params, demos, args.rows),
            "heldout_true_env": true_env["success"],
            "solved": true_env["solved"],
        }

    checkpoints = sorted({0, args.repeats // 4, args.repeats // 2, args.repeats})
    before = measure(agent.manager)
    rows = {}
    for arm in args.arms:
        config = dataclasses.replace(base, demonstration_share=ARMS[arm])
        init, iteration = cem.make_iteration(models, world, tables, config, "manager")
        learn = jax.jit(functools.partial(_learn, iteration.learn, agent, success, active, every))
        state = init(agent.manager)
        curve = {0: before}
        for r in range(1, args.repeats + 1):
            state, _ = learn(state, jax.random.fold_in(jax.random.key(ctx_seed + 2), r),
                             demos if ARMS[arm] > 0 else None)  # fmt: skip
            if r in checkpoints:
                curve[r] = measure(state.ema)
                if not args.quiet:
                    print(arm, r, {k: v for k, v in curve[r].items() if k != "solved"},
                          flush=True)  # fmt: skip
        test = sign_test(before["solved"], curve[args.repeats]["solved"])
        rows[arm] = {"about": ABOUT[arm], "demonstration_share": ARMS[arm],
                     "curve": {str(k): v for k, v in curve.items()}, "sign_test": test}  # fmt: skip

    meta = common.provenance(argv, started, began)
    meta["preset_full"] = None  # the run's preset is in `run`
    data = {**meta, "run": run.identity, "folder": args.run, "rollouts": args.rollouts,
            "learning_rate": args.learning_rate, "repeats": args.repeats,
            "n_rollouts": args.n_rollouts, "games": args.games,
            "rollout_metrics": {k: float(np.asarray(v)) for k, v in roll.items()},
            "arms": rows}  # fmt: skip
    stem = f"cem_drift_probe_{run.identity['preset']}_seed{seed}" + (
        f"_{args.tag}" if args.tag else ""
    )
    common.write_results(stem, data, table(data, checkpoints), common.RESULTS)
    return 0


def _learn(learn, agent, success, active, every, state, key, demos):
    """One learning step of the iteration on the collected batch (`every`, re-weighted)."""
    return learn(state, agent, key, success, active,
                 lambda w: every.replace(weight=w.reshape(-1)), demos)  # fmt: skip


def table(data: dict, checkpoints) -> str:
    lines = [
        common.provenance_line(data),
        "",
        f"The manager CEM's learning step repeated on one batch of {data['n_rollouts']} "
        f"{data['rollouts']} rollouts in the MWM of `{data['folder']}` (rollout success "
        f"{data['rollout_metrics']['success']:.3f}), at {data['learning_rate']:g}; after each "
        "number of steps (10 Adam updates and the EMA each), the EMA manager, greedy. The "
        "one batch is reused where the stage rolls out afresh each iteration, to isolate what "
        "the step does with the data; a taught proposal the rollouts' manager redrew (the "
        "preset's `resample_proposals`) is a sample, so not all are reproduced at step 0:",
        "",
        "| arm | batches | steps | taught tuples reproduced | held-out demo rows exact | "
        "train demo rows exact | held-out true env |",
        "|---|---|---|---|---|---|---|",
    ]
    for arm, row in data["arms"].items():
        for k in checkpoints:
            m = row["curve"][str(k)]
            lines.append(
                f"| {arm} | {row['about']} | {k} | {m['taught_reproduced']:.3f} | "
                f"{m['heldout_demos_exact']:.3f} | {m['train_demos_exact']:.3f} | "
                f"{m['heldout_true_env']:.3f} |"
            )
    lines += ["", "Sign test, held-out true env after all steps vs before (won / lost, p):"]
    for arm, row in data["arms"].items():
        t = row["sign_test"]
        lines.append(f"- {arm}: {t['wins']} / {t['losses']}, p {t['p_two_sided']:.2g}")
    lines += [
        "",
        f"{data['games']} held-out games (the manager_cem stage's), greedy manager and "
        "employee; demo rows: the first "
        "rows of the held-out split and of the imitation manager's train rows; the sign test "
        "is exact and two-sided over the games whose outcome differs.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
