"""The hierarchical agent in the true JAX env, batched over games.

The manager proposes a subgoal, the employee acts for at most `employee_steps` steps (one
retry per failed step), until the goal item is held or `budget` subgoals have been
proposed. Policies are any `ManagerFn` / `EmployeeFn` (trained networks through
`agents.policies`, or scripted ones), so the same evaluation serves SCOPE, its ablations
and the baselines.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.agents import rollout
from scope_jax.env import core
from scope_jax.env.types import Task
from scope_jax.world.compiled import World


def make_evaluate(world: World, manager, employee, budget: int = 10, employee_steps: int = 8,
                  retry: bool = True, *, sampled_retry: bool = False,
                  resample_proposals: bool = False, resample_repeats: bool = False):  # fmt: skip
    """`evaluate(key, tasks, proposals=None) -> ManagerTrace` batched over the tasks'
    leading axis.  With `proposals` ([B, budget, I]) no manager decides: the employee is
    guided by a fixed subgoal sequence per game and `manager` is
    `policies.fixed_sequence_manager` (`rollout.manager_rollout(proposals=...)`).
    `sampled_retry`, `resample_proposals`, `resample_repeats`: as in
    `rollout.manager_rollout` (the last two only with a deciding manager). The true env
    keeps the state an episode reached."""
    transition = rollout.env_transition(world)

    def one(key, task: Task, proposals=None, skip_done: bool = False):
        return rollout.manager_rollout(
            key, manager, employee, transition, core.reset(world, task),
            budget, employee_steps, retry, skip_done, proposals,
            sampled_retry=sampled_retry,
            resample_proposals=resample_proposals and proposals is None,
            resample_repeats=resample_repeats and proposals is None,
        )  # fmt: skip

    def evaluate(key, tasks: Task, proposals=None):
        keys = game_keys(key, tasks.goal.shape[0])
        if tasks.goal.shape[0] == 1:
            # One game runs unbatched, so a finished subgoal or game skips the rest of its
            # work (`lax.cond` only branches outside vmap).
            first = lambda x: None if x is None else x[0]  # noqa: E731
            trace = one(keys[0], jax.tree.map(first, tasks), first(proposals), skip_done=True)
            return jax.tree.map(lambda x: x[None], trace)
        return jax.vmap(one)(keys, tasks, proposals)

    return evaluate


def game_keys(key, n: int):
    """The per-game keys of a batch of `n` games: `key` split `n` ways, or `key` itself when
    it already is `n` typed keys. So a subset of a batch's games, given the batch's keys at
    those games (`jax.random.split(key, N)[index]`), plays each game with the draws it had
    in the whole batch."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) and key.ndim == 1:
        if key.shape[0] != n:
            raise ValueError(f"{key.shape[0]} per-game keys for a batch of {n} games")
        return key
    return jax.random.split(key, n)


def summarize(trace) -> dict:
    """Ultimate success, subgoal success, env steps, invalid-action rate."""
    active = np.asarray(trace.active)
    reached = np.asarray(trace.reached)
    steps = np.asarray(trace.steps)
    return {
        "games": int(active.shape[0]),
        "success": float(np.asarray(trace.success).mean()),
        "subgoal_success": float(reached.sum() / max(active.sum(), 1)),
        "subgoals_per_game": float(active.sum(1).mean()),
        "mean_env_steps": float(steps.mean()),
        "invalid_action_rate": float(np.asarray(trace.invalid).sum() / max(steps.sum(), 1)),
    }


def solved_string(success) -> str:
    """Per-game outcomes as a '0'/'1' string, game order kept: two agents measured on the
    same games can then be compared game by game (a paired test), at 1 byte a game."""
    return "".join("1" if s else "0" for s in np.asarray(success).reshape(-1))


def timed_evaluation(evaluate, key, tasks: Task) -> tuple[dict, object]:
    """Run once to compile, then time a second run; adds wall time per game."""
    run = jax.jit(evaluate)
    start = time.perf_counter()
    jax.block_until_ready(run(key, tasks))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    trace = jax.block_until_ready(run(key, tasks))
    seconds = time.perf_counter() - start
    summary = summarize(trace)
    n = int(jnp.shape(tasks.goal)[0])
    summary |= {
        "seconds_batched": seconds,
        "seconds_per_game_batched": seconds / max(n, 1),
        "first_call_with_compile_s": compile_s,
    }
    return summary, trace
