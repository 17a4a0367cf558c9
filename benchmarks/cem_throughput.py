"""Trajectories per second of one employee CEM iteration (rollouts in the EWM, then the
appendix's 10 updates of batch 256): the whole iteration as one jitted XLA program,
against the same rollouts driven from Python, side by side in this process; and the
one-program iteration sharded over 1, 2 and 4 forced host devices (`scope_jax.parallel`).

    python benchmarks/cem_throughput.py                         # cpu preset, 16..4096
    python benchmarks/cem_throughput.py --batch-sizes 16,256 --devices 1,2
    python benchmarks/cem_throughput.py --quick --output /tmp/cem.json

Per batch size B (rollouts per iteration):
  * iteration: `jit(iteration)` (rollout + update), trajectories/s = B / seconds;
  * rollout: the same program's rollout phase alone (`iteration.collect`); the update
    phase is the difference, and it is the same jitted code on either side;
  * Python-driven rollout (B <= --python-max): for each trajectory, for each step, one
    jitted call (the exploring employee's attempts and the EWM step), the host checking
    whether the subgoal is reached, as a host-side environment loop does; the
    Python-driven iteration is that plus the same update.  The one program equals the
    piecewise loop bit for bit in `tests/test_cem.py`; here the per-step keys differ, so
    the two success rates are recorded side by side as the check.
Both sides are timed after compilation, best of `--repeats` (the Python side above batch
64 once).  The sharded runs each start a fresh process (the device count is fixed when JAX
starts) and record trajectories/s and how far their updated parameters are from the
first run's; on 2 cores, 4 host devices share 2 cores, so that figure shows the
partitioning's cost and correctness here, not an accelerator's speed-up.

Parameters are random-initialised at the preset's widths: no episode ends early inside
the one program (a scan runs every step), the costliest case for it, while the Python
side stops each trajectory at its subgoal.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks.common import finish, run_header  # noqa: E402

DEFAULT_OUTPUT = os.path.join(ROOT, "benchmarks", "results", "cem_throughput.json")
N_STARTS = 512


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", help="model preset (default cpu)")
    parser.add_argument(
        "--batch-sizes",
        default="16,64,256,1024,4096",
        help="rollouts per iteration (default 16,64,256,1024,4096)",
    )
    parser.add_argument(
        "--python-max",
        type=int,
        default=4096,
        help="largest batch the Python-driven side runs (default 4096)",
    )
    parser.add_argument("--devices", default="1,2,4", help="forced host device counts")
    parser.add_argument(
        "--sharded-batch",
        type=int,
        default=256,
        help="rollouts per iteration of the sharded runs (default 256)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed iterations (>= 1)")
    parser.add_argument("--output", default=DEFAULT_OUTPUT)
    parser.add_argument("--quick", action="store_true", help="smoke preset, sizes 4 and 8")
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.preset, args.batch_sizes, args.repeats = "smoke", "4,8", 1
        args.devices, args.sharded_batch = "1,2", 8
    try:
        args.batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
        args.devices = [int(d) for d in args.devices.split(",") if d]
    except ValueError:
        parser.error("--batch-sizes and --devices take comma-separated integers")
    if args.repeats < 1 or min(args.batch_sizes) < 1:
        parser.error("--repeats and --batch-sizes must be >= 1")
    return args


def setup(preset: str):
    """(models, agent, starts, tables, world): random parameters, 512 sampled tasks whose
    subgoal is one of their goal item from an empty inventory."""
    from scope_jax.agents import cem, policies
    from scope_jax.env import tasks
    from scope_jax.pipeline.setup import pipeline_config, rollout_models, rollout_width
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    tokenizer, world = default_tokenizer(), default_world()
    config = pipeline_config(preset, tokenizer.vocab_size)
    keys = jax.random.split(jax.random.key(1), N_STARTS)
    goals = jnp.arange(N_STARTS) % world.n_goals
    batch = jax.vmap(lambda k, g: tasks.sample_task(k, world, g))(keys, goals)
    width = rollout_width(config, batch.commands)
    models = rollout_models(config, width)
    agent = policies.init_params(models, jax.random.key(0), tokenizer.tables)
    counts = jnp.zeros((N_STARTS, world.n_items), jnp.int32)
    subgoal = counts.at[jnp.arange(N_STARTS), batch.goal].set(1)
    starts = cem.Starts(prev_counts=counts, counts=counts, seen=subgoal, true=subgoal,
                        goal=batch.goal, commands=batch.commands[:, :width])  # fmt: skip
    return models, agent, starts, tokenizer.tables, world


def _config(batch: int):
    from scope_jax.agents import cem

    # The appendix's options, the rollout count varied; keep_failed 0.15 as there, so the
    # learning step has tuples to learn from although the untrained employee rarely wins.
    return cem.employee_cem(n_rollouts=batch)


def _timed(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times), out


def python_rollout(models, world, tables, config, agent):
    """The rollout phase with Python in the loop, as a host-side environment loop runs it:
    for each trajectory, for each step, one jitted call (the exploring employee's
    attempt(s) and the EWM step: `employee_rollout` with one step), and the host reads
    whether the subgoal is reached and stops that trajectory early.  The same
    computation per step as the one program; its random keys are drawn per step, so the
    two sample different (equally distributed) trajectories: the success rates are
    recorded side by side as the check."""
    from scope_jax.agents import cem, policies, rollout

    act = cem.exploring_employee(policies.employee_fn(models, agent, tables), world, tables,
                                 config.exploration)  # fmt: skip
    transition = policies.ewm_transition(models, agent, world, tables)

    @jax.jit
    def start(b):
        return (cem.task_state(world, b.goal, b.commands, b.counts),
                cem.task_state(world, b.goal, b.commands, b.prev_counts))  # fmt: skip

    @jax.jit
    def step(key, state, prev, seen, true):
        trace = rollout.employee_rollout(key, act, transition, state, prev, seen, true, 1,
                                         config.retry)  # fmt: skip
        return trace.final_state, trace.final_prev, trace.reached

    def run(key, starts):
        k_pick, k_roll = jax.random.split(key)
        pick = np.asarray(jax.random.randint(k_pick, (config.n_rollouts,), 0,
                                             starts.goal.shape[0]))  # fmt: skip
        keys = jax.random.split(k_roll, config.n_rollouts)
        reached = []
        for i, p in enumerate(pick):
            b = jax.tree.map(lambda x, p=p: x[p], starts)
            state, prev = start(b)
            done = False
            for k in jax.random.split(keys[i], config.max_steps):
                state, prev, hit = step(k, state, prev, b.seen, b.true)
                if bool(hit):
                    done = True
                    break
            reached.append(done)
        return np.mean(reached)

    return run


def compare_sizes(args, models, agent, starts, tables, world) -> list[dict]:
    from scope_jax.agents import cem

    rows = []
    for batch in args.batch_sizes:
        config = _config(batch)
        init, iteration = cem.make_iteration(models, world, tables, config, "employee")
        state = init(agent.employee)
        key = jax.random.key(batch)
        fused = jax.jit(iteration)
        t0 = time.perf_counter()
        jax.block_until_ready(fused(state, agent, key, starts))
        first = time.perf_counter() - t0
        call = functools.partial(fused, state, agent, key, starts)
        f_best, f_median, out = _timed(call, args.repeats)

        def collect(key, starts, config=config, iteration=iteration):
            k_pick, k_roll = jax.random.split(key)
            pick = jax.random.randint(k_pick, (config.n_rollouts,), 0, starts.goal.shape[0])
            batch_starts = jax.tree.map(lambda x: x[pick], starts)
            success, _, _, metrics = iteration.collect(agent, k_roll, batch_starts)
            return jnp.mean(success), metrics

        collect = jax.jit(collect, static_argnames=("config", "iteration"))
        jax.block_until_ready(collect(key, starts))
        r_best, _, (r_success, _) = _timed(functools.partial(collect, key, starts), args.repeats)
        learn_s = max(f_best - r_best, 0.0)  # the update phase, the same jitted code for both
        row = {"batch": batch, "iteration_seconds": f_best, "iteration_seconds_median": f_median,
               "iteration_trajectories_per_s": batch / f_best, "iteration_first_call_s": first,
               "rollout_seconds": r_best, "rollout_trajectories_per_s": batch / r_best,
               "update_seconds": learn_s, "rollout_success": float(r_success),
               "iteration_success": float(out[1]["success"])}  # fmt: skip
        if batch <= args.python_max:
            loop = python_rollout(models, world, tables, config, agent)
            loop(key, starts)  # compile the pieces
            p_best, p_median, p_success = _timed(functools.partial(loop, key, starts),
                                                 args.repeats if batch <= 64 else 1)  # fmt: skip
            row |= {"python_rollout_seconds": p_best,
                    "python_rollout_trajectories_per_s": batch / p_best,
                    "python_rollout_success": float(p_success),
                    "rollout_speedup": p_best / r_best,
                    "python_iteration_seconds": p_best + learn_s,
                    "iteration_speedup": (p_best + learn_s) / f_best}  # fmt: skip
        rows.append(row)
        print(f"batch {batch:5d}: iteration {batch / f_best:8.1f} traj/s (rollout "
              f"{batch / r_best:8.1f} traj/s, update {learn_s:.2f} s)"
              + (f"; Python-driven rollout {row['python_rollout_trajectories_per_s']:7.1f} "
                 f"traj/s: rollout x{row['rollout_speedup']:.1f}, iteration "
                 f"x{row['iteration_speedup']:.2f}" if "rollout_speedup" in row else ""),
              flush=True)  # fmt: skip
    return rows


def _gap(a, b) -> float:
    return max((float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
                if np.size(x)), default=0.0)  # fmt: skip


def worker(args) -> None:
    """One sharded run in this process (started with forced host devices)."""
    from scope_jax import parallel
    from scope_jax.agents import cem

    models, agent, starts, tables, world = setup(args.preset)
    config = _config(args.sharded_batch)
    n = args.worker
    mesh = parallel.make_mesh(n) if n > 1 else None
    init, iteration = cem.make_iteration(models, world, tables, config, "employee", mesh=mesh)
    state = init(agent.employee)
    state, agent_r, starts_r = parallel.replicate((state, agent, starts), mesh)
    fused = jax.jit(iteration)
    key = jax.random.key(0)
    t0 = time.perf_counter()
    out, _ = jax.block_until_ready(fused(state, agent_r, key, starts_r))
    first = time.perf_counter() - t0
    best, median, _ = _timed(lambda: fused(state, agent_r, key, starts_r), args.repeats)
    np.savez(args.worker_out, *[np.asarray(x) for x in jax.tree.leaves(out.params)])
    print(json.dumps({"devices": len(jax.devices()), "mesh": n, "seconds": best,
                      "seconds_median": median, "first_call_s": first,
                      "trajectories_per_s": args.sharded_batch / best}))  # fmt: skip


def sharded_scaling(args) -> list[dict]:
    rows, reference = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.devices:
            out = os.path.join(tmp, f"params{n}.npz")
            env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
            command = [sys.executable, os.path.abspath(__file__), "--worker", str(n),
                       "--worker-out", out, "--preset", args.preset,
                       "--sharded-batch", str(args.sharded_batch),
                       "--repeats", str(args.repeats)]  # fmt: skip
            done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"sharded worker ({n} devices) failed:\n{done.stderr[-3000:]}")
            row = json.loads(done.stdout.strip().splitlines()[-1])
            with np.load(out) as f:
                params = [f[k] for k in sorted(f.files, key=lambda s: int(s.split("_")[1]))]
            reference = params if reference is None else reference
            row["params_gap_vs_first"] = _gap(params, reference)
            rows.append(row)
            print(
                f"{n} device(s): {row['trajectories_per_s']:.1f} traj/s, params gap vs "
                f"{args.devices[0]} device(s): {row['params_gap_vs_first']:.2e}",
                flush=True,
            )
    base = rows[0]["trajectories_per_s"]
    for row in rows:
        row["scaling_vs_first"] = row["trajectories_per_s"] / base
    return rows


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.worker is not None:
        worker(args)
        return {}
    began = time.perf_counter()
    models, agent, starts, tables, world = setup(args.preset)
    result = run_header("cem_throughput") | {
        "preset": args.preset,
        "parameters": "random init",
        "sizes": compare_sizes(args, models, agent, starts, tables, world),
        "sharded": {"batch": args.sharded_batch, "runs": sharded_scaling(args)},
    }
    return finish(result, began, args.output)


if __name__ == "__main__":
    main()
