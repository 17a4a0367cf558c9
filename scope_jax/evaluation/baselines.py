"""The rows of the paper's Table 1 that are not a trained manager, on batches of games in
the true JAX env, with the same metrics as the hierarchical agent (`summarize`):

* `fixed_sequence_success`: SCOPE without manager RL: the trained employee guided by a
  fixed hand-engineered subgoal sequence per game, taken from a validation trajectory
  with the same goal (`sequences_by_goal`); no manager adapts it to what was reached;
* `random_agent_success`: the floor: random actions of the task (the exploration rule,
  `agents.exploration`) for the same budget of subgoals x steps;
* `planner_success`: the ceiling: the expert planner, re-planned from the current state.

Each also says which games it solved (`solved`, `hierarchical.solved_string`, in the
games' order), so that a row can be compared with another game by game (a paired test).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.agents import policies
from scope_jax.agents.exploration import random_action_tokens
from scope_jax.env.types import Task
from scope_jax.evaluation.hierarchical import make_evaluate, solved_string, summarize
from scope_jax.evaluation.reports import success_by_plan_length
from scope_jax.planning.planner import rollout_plan
from scope_jax.text.parse import parse_action
from scope_jax.world.compiled import World


def sequences_by_goal(split, decomposition: str, world: World, budget: int) -> dict:
    """{goal item: [budget, I] dense subgoal sequence} from the first trajectory of each
    goal in `split` (a `data.types.Split`), zero padded (a zero row proposes nothing),
    cut to `budget`."""
    from scope_jax.data.subgoals import dense_subgoals

    subgoals = split.subgoals[decomposition]
    goals = np.asarray(split.demos.tasks(world).goal)
    n_items = world.n_items
    found: dict[int, np.ndarray] = {}
    for s in range(len(goals)):
        goal = int(goals[s])
        if goal in found:
            continue
        rows = subgoals.rows(int(s))
        dense = np.asarray(dense_subgoals(subgoals.items[rows], subgoals.counts[rows], n_items))
        sequence = np.zeros((budget, n_items), np.int32)
        sequence[: min(len(dense), budget)] = dense[:budget]
        found[goal] = sequence
    return found


def proposals_for(tasks: Task, sequences: dict, n_items: int, budget: int):
    """[B, budget, I] proposals for the games, and which games had a sequence of their
    goal; a game without one gets {goal: 1} at every slot (the non-hierarchical choice)."""
    goals = np.asarray(tasks.goal)
    out = np.zeros((len(goals), budget, n_items), np.int32)
    covered = np.zeros(len(goals), bool)
    for b, goal in enumerate(goals):
        if int(goal) in sequences:
            out[b], covered[b] = sequences[int(goal)], True
        else:
            out[b, :, int(goal)] = 1
    return jnp.asarray(out), covered


def fixed_sequence_success(models, agent, world: World, tables, tasks: Task, proposals, key,
                           budget: int, employee_steps: int,
                           sampled_retry: bool = False) -> dict:  # fmt: skip
    """The greedy employee under fixed proposals [B, budget, I]: the paper's metrics.
    `sampled_retry`: the employee's retry drawn from its sampling twin, as the presets'
    acting options have it for the hierarchical agent (off: Table 1's row as it was)."""
    evaluate = make_evaluate(
        world, policies.fixed_sequence_manager(models, tables),
        policies.employee_fn(models, agent, tables, greedy=True), budget, employee_steps,
        sampled_retry=sampled_retry,
    )  # fmt: skip
    trace = jax.jit(evaluate)(key, tasks, proposals)
    return summarize(trace) | {"solved": solved_string(trace.success)}


def random_employee(world: World, tables, length: int):
    """An employee that ignores what it sees: a random action of the task every step."""

    def act(key, view):
        tokens = random_action_tokens(world, tables, key, view.commands, length)
        return tokens, parse_action(tables, tokens)

    return act


def random_agent_success(models, world: World, tables, tasks: Task, key, budget: int,
                         employee_steps: int, plan_length=None) -> dict:  # fmt: skip
    """Random actions for `budget` x `employee_steps` steps, the goal as the only subgoal
    (with `plan_length` [B], also its success per planner-plan-length bucket)."""
    n = tasks.goal.shape[0]
    proposals = jnp.zeros((n, budget, world.n_items), jnp.int32)
    proposals = proposals.at[jnp.arange(n), :, tasks.goal].set(1)
    evaluate = make_evaluate(
        world, policies.fixed_sequence_manager(models, tables),
        random_employee(world, tables, models.length), budget, employee_steps,
    )  # fmt: skip
    trace = jax.jit(evaluate)(key, tasks, proposals)
    out = summarize(trace) | {"solved": solved_string(trace.success)}
    if plan_length is not None:
        out["success_by_plan_length"] = success_by_plan_length(trace.success, plan_length)
    return out


def planner_success(world: World, tasks: Task, max_steps: int) -> dict:
    """The planner's success and actions (the ceiling) on the same games."""
    out = jax.jit(jax.vmap(lambda task: rollout_plan(world, task, max_steps)))(tasks)
    solved = np.asarray(out.solved)
    length = np.asarray(out.length)
    return {
        "games": int(solved.size),
        "success": float(solved.mean()),
        "solved": solved_string(solved),
        "mean_env_steps": float(length.mean()),
        "invalid_action_rate": float(
            (~np.asarray(out.results.valid) & np.asarray(out.active)).sum() / max(length.sum(), 1)
        ),
    }
