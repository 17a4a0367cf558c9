"""The gymnax interface's cost: steps/s through `TextCraft.step` against `core.step` on
the same action streams and batch sizes.

Forms, each `jit(lax.scan(vmap(...)))` over T steps of a batch of B envs:

* `core`: `core.step` on structured actions (the discrete stream decoded beforehand, as
  benchmarks/env_throughput.py's "structured" form: no decoding in the timed loop);
* `decode_core`: the wrapper's own work per step: `TextCraft.decode` + `core.step`;
* `core_obs`: `core.step` on the structured actions plus what a policy reads after every
  step, the observation vector and the action mask of the new state, with no decoding
  and no auto-reset: the floor any interface that hands out this observation pays. The
  ratio gymnax / core_obs is the interface's own cost (decoding, auto-reset, `info`)
  over the observation it hands out. The task passes every step through a select on a
  condition that never holds (as the auto-reset's select on `done`): without it the task
  is a loop constant, and XLA hoists everything that depends on it alone (the goal's
  one-hot, the command ids, the mask's recipe lookups) out of the loop, which no loop
  that resets can do (a floor too fast; `core_obs_hoisted` is that form, kept to show by
  how much);
* `gymnax`: the whole `TextCraft.step`: decode, `core.step`, reward and done, the
  auto-reset (cleared in place where done), the observation vector and
  `info["action_mask"]`. The scan carries the observation and the mask, as a training
  loop that reads them does (otherwise XLA would drop them);
* `gymnax_no_mask`: the same step, the mask not read (XLA then drops its computation: what
  a library that ignores `info`, such as rejax's PPO, pays);
* `gymnax_lookup_mask`: the same step with the mask as it was computed before
  2026-12-24's dbaaf5d (each step looking up every command slot's recipe, then the
  recipe's input kinds, items and counts, where the env now reads two precomputed rows
  per slot): the change measured in one process, on the same streams;
* `gymnax_base`: what gymnax's own `Environment.step` costs on the same env (a whole reset
  state and observation built every step and selected where done), with the mask read:
  the plain subclass, and this wrapper before it overrode `step`.

Actions: uniformly random over the `Discrete(K)` space (episodes end at the 80-step limit,
so auto-resets happen). Timing: compiled ahead of time, best of `--repeats` calls (at
least `--min-time` s); steps/s = T * B / seconds. The ratio gymnax / core is the figure
to quote; the issue's target is a wrapper cost <= 10% (ratio >= 0.9) at B >= 1024.

    python benchmarks/gymnax_throughput.py
    python benchmarks/gymnax_throughput.py --quick --output /tmp/g.json   # smoke run
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from gymnax.environments import environment  # noqa: E402

from benchmarks.common import finish, run_header  # noqa: E402
from scope_jax.env import core  # noqa: E402
from scope_jax.gymnax import TextCraft, make_params  # noqa: E402
from scope_jax.gymnax.env import filled_slots  # noqa: E402
from scope_jax.world.compiled import SLOT_ITEM, SLOT_TAG  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--batch-sizes", type=lambda s: [int(x) for x in s.split(",")], default=[64, 1024, 4096]
    )
    parser.add_argument("--steps", type=int, default=200, help="scan length T")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--tasks", type=int, default=4096, help="the reset pool's size")
    parser.add_argument("--min-time", type=float, default=1.0)
    parser.add_argument("--quick", action="store_true", help="B 64,1024, T 40, 1 repeat")
    parser.add_argument("--output", default=os.path.join(HERE, "results", "gymnax_throughput.json"))
    args = parser.parse_args(argv)
    for name, value in (("--steps", args.steps), ("--repeats", args.repeats)):
        if value < 1:
            parser.error(f"{name} must be >= 1, got {value}")
    if any(b < 1 for b in args.batch_sizes):
        parser.error(f"--batch-sizes must all be >= 1, got {args.batch_sizes}")
    if args.quick:
        args.batch_sizes, args.steps, args.repeats, args.min_time = [64, 1024], 40, 1, 0.0
    return args


def timed(fn, *args, repeats: int, min_time: float) -> dict:
    began = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - began
    times, total = [], 0.0
    while len(times) < repeats or (total < min_time and total < 20):
        began = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - began)
        total += times[-1]
    return {
        "compile_s": compile_s,
        "best_s": min(times),
        "median_s": float(np.median(times)),
        "calls": len(times),
    }


def lookup_mask(env: TextCraft, state) -> jax.Array:
    """The action mask as `TextCraft.action_mask` computed it before dbaaf5d: the same
    values (tests/test_gymnax.py checks it on a random stream), the command's recipe and
    the recipe's input kinds, items and counts looked up every step."""
    world, s, task = env.world, state.core, state.core.task
    filled = filled_slots(task)
    recipe = world.command_recipe[jnp.maximum(task.commands, 0)]
    kind = world.recipe_input_kind[recipe]  # [M, K]
    index = jnp.maximum(world.recipe_input_index[recipe], 0)
    held = jnp.where(s.present, s.counts, -1)
    tag_best = jnp.where(env.members >= 0, held[jnp.maximum(env.members, 0)], -1).max(1)
    n_tags = env.members.shape[0]
    table = jnp.concatenate([held, tag_best, jnp.array([2**30], held.dtype)])
    where = jnp.select([kind == SLOT_ITEM, kind == SLOT_TAG],
                       [index, world.n_items + jnp.minimum(index, n_tags - 1)],
                       world.n_items + n_tags)  # fmt: skip
    have = table[where] >= world.recipe_input_count[recipe]
    return jnp.concatenate([filled & jnp.all(have, axis=1), state.get_item >= 0])


def forms(env: TextCraft, params):
    world = env.world
    step_core = jax.vmap(lambda s, a: core.step(world, s, a)[0])

    def run_core(state, actions):  # actions: structured, [T, B]
        final, _ = jax.lax.scan(lambda s, a: (step_core(s, a), None), state.core, actions)
        return final.counts.sum()

    def obs_floor(task_varies: bool):
        """The `core_obs` form (`task_varies`) or `core_obs_hoisted` (the task a loop
        constant); actions: structured, [T, B]."""

        def one(s, a):
            new = core.step(world, s.core, a)[0]
            if task_varies:
                # A select on a condition that never holds but XLA cannot prove, as an
                # auto-reset's select on `done`: the task is then no loop constant. (An
                # `optimization_barrier` also stops the hoisting, but blocks fusion too:
                # that floor read slower than the whole `TextCraft.step`.)
                never = new.steps < 0
                new = new.replace(task=jax.tree.map(lambda x: jnp.where(never, -1, x), new.task))
            s = s.replace(core=new)
            return s, env.get_obs(s), env.action_mask(s)

        def run(state, obs, mask, actions):
            def body(carry, a):
                s, _, _ = carry
                return jax.vmap(one)(s, a), None

            (final, o, m), _ = jax.lax.scan(body, (state, obs, mask), actions)
            return final.core.counts.sum() + o.sum() + m.sum()

        return run

    def run_decode_core(state, actions):  # [T, B] ints
        def body(s, a):
            return jax.vmap(
                lambda s, a: s.replace(
                    core=core.step(world, s.core, env.decode(s, a))[0], time=s.time + 1
                )
            )(s, a), None

        final, _ = jax.lax.scan(body, state, actions)
        return final.core.counts.sum()

    def run_gymnax(state, obs, mask, keys, actions):
        def body(carry, xs):
            s, _, _ = carry
            k, a = xs
            o, s, r, d, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(k, s, a, params)
            return (s, o, info["action_mask"]), r.sum() + d.sum()

        (final, o, m), out = jax.lax.scan(body, (state, obs, mask), (keys, actions))
        return final.core.counts.sum() + o.sum() + m.sum() + out.sum()

    def run_gymnax_no_mask(state, obs, mask, keys, actions):
        def body(carry, xs):
            s, _ = carry
            k, a = xs
            o, s, r, d, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(k, s, a, params)
            return (s, o), r.sum() + d.sum()

        (final, o), out = jax.lax.scan(body, (state, obs), (keys, actions))
        return final.core.counts.sum() + o.sum() + out.sum()

    def run_gymnax_lookup_mask(state, obs, mask, keys, actions):
        def body(carry, xs):
            s, _, _ = carry
            k, a = xs
            o, s, r, d, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(k, s, a, params)
            return (s, o, jax.vmap(lambda s: lookup_mask(env, s))(s)), r.sum() + d.sum()

        (final, o, m), out = jax.lax.scan(body, (state, obs, mask), (keys, actions))
        return final.core.counts.sum() + o.sum() + m.sum() + out.sum()

    def base_step(k, s, a):
        o, s, r, d, info = environment.Environment.step(env, k, s, a, params)
        return o, s, r, d, info | {"action_mask": env.action_mask(s)}

    def run_gymnax_base(state, obs, mask, keys, actions):
        def body(carry, xs):
            s, _, _ = carry
            k, a = xs
            o, s, r, d, info = jax.vmap(base_step)(k, s, a)
            return (s, o, info["action_mask"]), r.sum() + d.sum()

        (final, o, m), out = jax.lax.scan(body, (state, obs, mask), (keys, actions))
        return final.core.counts.sum() + o.sum() + m.sum() + out.sum()

    return {
        "core": run_core,
        "decode_core": run_decode_core,
        "core_obs": obs_floor(task_varies=True),
        "core_obs_hoisted": obs_floor(task_varies=False),
        "gymnax": run_gymnax,
        "gymnax_no_mask": run_gymnax_no_mask,
        "gymnax_lookup_mask": run_gymnax_lookup_mask,
        "gymnax_base": run_gymnax_base,
    }


def main(argv=None) -> dict:
    args = parse_args(argv)
    began = time.perf_counter()
    result = run_header("gymnax_throughput") | {"steps": args.steps, "tasks": args.tasks}
    env = TextCraft()
    params = make_params(env, n_tasks=args.tasks)
    runs = forms(env, params)
    rows = {}
    for batch in args.batch_sizes:
        key = jax.random.key(batch)
        k_reset, k_act, k_step = jax.random.split(key, 3)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, batch), params
        )
        mask = jax.vmap(env.action_mask)(state)
        actions = jax.random.randint(k_act, (args.steps, batch), 0, env.num_actions)
        keys = jax.random.split(k_step, args.steps * batch).reshape(args.steps, batch)
        # The structured stream: what the discrete actions decode to along the gymnax run.
        structured = jax.jit(
            lambda s, acts: jax.lax.scan(
                lambda s, a: (
                    jax.vmap(
                        lambda s, a: s.replace(
                            core=core.step(env.world, s.core, env.decode(s, a))[0]
                        )
                    )(s, a),
                    jax.vmap(env.decode)(s, a),
                ),
                s,
                acts,
            )[1]
        )(state, actions)
        inputs = {
            "core": (state, structured),
            "decode_core": (state, actions),
            "core_obs": (state, obs, mask, structured),
            "core_obs_hoisted": (state, obs, mask, structured),
        }
        row = {}
        for name, fn in runs.items():
            args_ = inputs.get(name, (state, obs, mask, keys, actions))
            row[name] = timed(fn, *args_, repeats=args.repeats, min_time=args.min_time)
            row[name]["steps_per_s"] = args.steps * batch / row[name]["best_s"]
        for name in runs:
            if name != "core":
                row[f"ratio_{name}_to_core"] = row[name]["steps_per_s"] / row["core"]["steps_per_s"]
        row["ratio_gymnax_to_gymnax_lookup_mask"] = (
            row["gymnax"]["steps_per_s"] / row["gymnax_lookup_mask"]["steps_per_s"]
        )
        row["ratio_gymnax_to_core_obs"] = (
            row["gymnax"]["steps_per_s"] / row["core_obs"]["steps_per_s"]
        )
        print(
            f"B={batch:6d}  core {row['core']['steps_per_s']:12,.0f}  "
            + "  ".join(
                f"{name} {row[name]['steps_per_s']:10,.0f} ({row[f'ratio_{name}_to_core']:.3f})"
                for name in runs
                if name != "core"
            )
            + " steps/s (ratio to core); gymnax / core_obs "
            + f"{row['ratio_gymnax_to_core_obs']:.3f}"
        )
        rows[str(batch)] = row
    result["forms"] = rows
    big = [r for b, r in rows.items() if int(b) >= 1024]
    result["target"] = {
        "wrapper_cost_at_most": 0.10,
        "batches": [b for b in rows if int(b) >= 1024],
        "met": bool(big) and min(r["ratio_gymnax_to_core"] for r in big) >= 0.9,
        "met_without_mask": bool(big)
        and min(r["ratio_gymnax_no_mask_to_core"] for r in big) >= 0.9,
        # The same bound measured over the observation floor (`core_obs`), not a target
        # the issue sets: whether the interface itself, beyond computing what it hands
        # out, costs <= 10%.
        "interface_over_observation_at_most_10pct": bool(big)
        and min(r["ratio_gymnax_to_core_obs"] for r in big) >= 0.9,
    }
    return finish(result, began, args.output)


if __name__ == "__main__":
    main()
