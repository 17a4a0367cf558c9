"""Where the rollouts start: Φ0 starts replayed in the true env, task sets of a split, and
the held-out sets every before / after figure is measured on (the same for each stage
and for the experiments, so figures compare).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax import keys
from scope_jax.agents import cem, policies, rollout
from scope_jax.agents.rollout import held
from scope_jax.data import corpus
from scope_jax.data.demos import instance_rows
from scope_jax.data.subgoals import dense_subgoals
from scope_jax.data.types import Dataset, shown_items
from scope_jax.env import core
from scope_jax.env.types import Task
from scope_jax.evaluation.games import agent_evaluate, as_task
from scope_jax.evaluation.hierarchical import solved_string, summarize
from scope_jax.memo import cached_by_identity
from scope_jax.pipeline import metrics as M
from scope_jax.pipeline.batches import subset
from scope_jax.pipeline.budget import DECOMPOSITION, HELDOUT, Budget, acting


def phi0_starts(
    dataset: Dataset,
    world,
    n: int,
    seed: int,
    split_name: str = HELDOUT,
    decomposition: str = DECOMPOSITION,
    exclude_held: bool = False,
):
    """A seeded subset of a split's Φ0 starts: env states (prev, current) at each
    subtrajectory's start, replayed in the true env, with the shown / true subgoal. With
    `exclude_held`, starts that already hold their subgoal are left out."""
    split = dataset[split_name]
    rows = corpus.phi0(split, decomposition, state_form="counts")
    candidates = np.arange(rows["goal"].shape[0])
    if exclude_held:
        # f_sg on the sparse subgoal: every listed item held in at least its count.
        items = rows["subgoal_items"]
        held_counts = np.take_along_axis(rows["state"], np.maximum(items, 0), 1)
        reached = np.all((items < 0) | (held_counts >= rows["subgoal_counts"]), -1)
        candidates = candidates[~reached]
    pick = candidates[subset(candidates.size, n, seed)]
    rows = {k: v[pick] for k, v in rows.items()}
    demos = split.demos
    traj = rows["trajectory"].astype(np.int64)
    task = Task(
        goal=jnp.asarray(rows["goal"], jnp.int32),
        commands=jnp.asarray(rows["commands"], jnp.int32),
        n_commands=jnp.asarray((rows["commands"] >= 0).sum(1), jnp.int32),
    )
    actions = jax.tree.map(lambda x: x[traj], demos.actions())
    steps = int(rows["start"].max(initial=0)) + 1
    prev, state = M.replay_to(world, task, actions, jnp.asarray(rows["start"]), steps=steps)
    counts = jnp.asarray(rows["subgoal_counts"], jnp.int32)
    true = dense_subgoals(jnp.asarray(rows["subgoal_items"], jnp.int32), counts, world.n_items)
    shown = shown_items(decomposition, rows["subgoal_items"], world.n_items)
    seen = dense_subgoals(jnp.asarray(shown, jnp.int32), counts, world.n_items)
    replayed_ok = bool(np.all(np.asarray(state.counts) == rows["state"]))
    return prev, state, seen, true, rows, replayed_ok


def employee_starts(starts_tuple) -> cem.Starts:
    """`phi0_starts`' output as the employee CEM's start table."""
    prev, state, seen, true, rows, _ = starts_tuple
    return cem.Starts(
        prev_counts=held(prev),
        counts=held(state),
        seen=seen,
        true=true,
        goal=state.task.goal,
        commands=state.task.commands,
    )


def employee_subgoal_success(
    models,
    agent,
    tables,
    world,
    starts: cem.Starts,
    key,
    max_steps: int,
    sampled_retry: bool = False,
) -> dict:
    """Greedy employee episodes from `starts` in the true env: subgoal success & co."""

    def state_of(counts, goal, commands):
        task = Task(goal=goal, commands=commands, n_commands=jnp.sum(commands >= 0))
        return core.state_from_counts(world, task, counts)

    make = jax.vmap(state_of)
    prev = make(starts.prev_counts, starts.goal, starts.commands)
    state = make(starts.counts, starts.goal, starts.commands)
    trace = M.employee_env_rollouts(
        models,
        agent,
        tables,
        world,
        prev,
        state,
        starts.seen,
        starts.true,
        key,
        greedy=True,
        max_steps=max_steps,
        sampled_retry=sampled_retry,
    )
    steps = np.asarray(trace.steps)
    return {
        "starts": int(steps.shape[0]),
        "subgoal_success": float(np.asarray(trace.reached).mean()),
        "env_steps_mean": float(steps.mean()),
        "invalid_rate": float(np.asarray(trace.invalid).sum() / max(steps.sum(), 1)),
    }


def heldout_employee_starts(dataset, world, seed: int, budget: Budget) -> cem.Starts:
    """The held-out Phi0 starts the employee's subgoal success is measured on (those that
    do not hold their subgoal yet)."""
    return employee_starts(
        phi0_starts(
            dataset,
            world,
            budget.eval_starts,
            keys.seed_for(seed, "employee_cem", keys.HELDOUT),
            HELDOUT,
            budget.decomposition,
            exclude_held=True,
        )
    )


def heldout_seed(seed: int) -> int:
    """The seed of the held-out games' subset (`heldout_games`) in a run of `seed`."""
    return keys.seed_for(seed, "manager_cem", keys.HELDOUT)


def heldout_games(dataset, world, seed: int, budget: Budget) -> cem.TaskStarts:
    """The held-out games the manager's ultimate success is measured on."""
    return split_tasks(dataset, HELDOUT, world, budget.manager_cem.eval_games, heldout_seed(seed))


def split_index(total: int, n: int | None, seed: int) -> np.ndarray:
    """The positions, ascending, of the seeded subset of n of a split's `total` task
    instances that `split_tasks` takes (all when n is None or n >= total)."""
    return np.arange(total) if n is None else subset(total, n, seed)


def split_tasks(dataset, split: str, world, n: int | None = None, seed: int = 0):
    """A seeded subset (all when n is None) of a split's task instances as `TaskStarts`."""
    tasks = dataset[split].demos.tasks(world)
    index = split_index(int(tasks.goal.shape[0]), n, seed)
    return cem.TaskStarts(goal=tasks.goal[index], commands=tasks.commands[index])


@cached_by_identity
def _task_sampler(world):
    """Jitted `keys [N] -> Task [N]`: a uniform goal, then `sample_task`, as the
    demonstrations' generator draws its tasks (`data.demos`)."""
    from scope_jax.env.tasks import sample_task

    return jax.jit(jax.vmap(lambda key: sample_task(key, world)))


def generated_tasks(world, n: int, seed: int, exclude=()) -> cem.TaskStarts:
    """`n` task instances drawn afresh as the demonstrations' generator draws them (not
    from any split), from the empty inventory, none of them an instance of a task in
    `exclude` (`Task`s or `TaskStarts`: the same `demos.instance_rows`, goal and command
    set, as the split tells instances apart).  Drawn in chunks of `max(n, 256)` on
    `fold_in(key(seed), chunk)`; the first `n` kept, in draw order, so the set depends on
    `seed` and `exclude` alone.  A drawn instance may repeat
    (a goal without distractors has one instance), as tasks do in the train split."""
    if n < 1:
        raise ValueError(f"generated_tasks needs n >= 1, got {n}")
    width = world.max_commands

    def rows(task):  # one hashable row per instance
        return [row.tobytes() for row in instance_rows(task.goal, task.commands, width)]

    excluded = {row for t in exclude for row in rows(t)}
    draw, base = _task_sampler(world), jax.random.key(seed)
    size, goals, commands, kept, chunk = max(n, 256), [], [], 0, 0
    while kept < n:
        if chunk >= 1000:  # every goal's instances excluded: say so instead of looping
            raise ValueError(f"generated_tasks kept {kept} of {n} after {chunk} chunks: "
                             "does `exclude` hold every instance the generator draws?")  # fmt: skip
        task = draw(jax.random.split(jax.random.fold_in(base, chunk), size))
        chunk += 1
        fresh = np.flatnonzero([row not in excluded for row in rows(task)])[: n - kept]
        goals.append(np.asarray(task.goal)[fresh])
        commands.append(np.asarray(task.commands)[fresh])
        kept += fresh.size
    return cem.TaskStarts(goal=jnp.asarray(np.concatenate(goals), jnp.int32),
                          commands=jnp.asarray(np.concatenate(commands), jnp.int32))  # fmt: skip


@cached_by_identity
def mwm_episodes(models, world, tables, config: cem.CEMConfig, shown_to_true=None):
    """Jitted `(agent, keys [N], tasks [N]) -> ManagerTrace` of the greedy manager without
    exploration in the MWM (`cem.greedy_manager_episodes`). The agent is an argument, so
    the before and after figures of a stage (other parameters, the same shapes) run one
    compiled program."""

    def run(agent, keys, tasks):
        return cem.greedy_manager_episodes(
            models, world, tables, config, agent, keys, tasks, shown_to_true
        )

    return jax.jit(run)


def mwm_success(
    models,
    agent,
    world,
    tables,
    config: cem.CEMConfig,
    tasks: cem.TaskStarts,
    key,
    shown_to_true=None,
) -> float:
    """Ultimate success of the greedy manager (no exploration) on `tasks` in the MWM, the
    world model the manager's CEM learns in: beside the true env's, how far the MWM's
    verdict is from the world's.  Returns (success, per-game `solved_string`)."""
    keys = jax.random.split(key, tasks.goal.shape[0])
    trace = mwm_episodes(models, world, tables, config, shown_to_true)(agent, keys, tasks)
    return float(np.asarray(trace.success).mean()), solved_string(trace.success)


def hierarchical_success(models, agent, world, tables, tasks: cem.TaskStarts, key, budget):
    """Greedy manager and employee in the true env on `tasks`: the paper's metrics, and
    which games were solved (`solved`, see `solved_string`)."""
    evaluate = agent_evaluate(
        models,
        world,
        tables,
        budget.subgoal_budget,
        budget.rollout_steps,
        budget.decomposition,
        **acting(budget),
    )
    trace = evaluate(agent, key, as_task(tasks))
    return summarize(trace) | {"solved": solved_string(trace.success)}


def demonstration_sequences(split, index, n_items: int, decomposition: str = DECOMPOSITION):
    """The subgoal sequences of the demonstrations `index` of `split` (a `data.types.
    Split`): ([G, S, I] true rows, [G, S, I] the rows as the agents see them, [G] how many
    are real), S the longest, zero padded."""
    subgoals = split.subgoals[decomposition]
    rows_of = [subgoals.rows(int(s)) for s in np.asarray(index)]
    n = np.array([subgoals.items[r].shape[0] for r in rows_of], np.int32)
    true = np.zeros((len(rows_of), max(1, int(n.max(initial=0))), n_items), np.int32)
    seen = np.zeros_like(true)
    for g, rows in enumerate(rows_of):
        items, counts = subgoals.items[rows], subgoals.counts[rows]
        true[g, : n[g]] = np.asarray(dense_subgoals(items, counts, n_items))
        shown = shown_items(decomposition, np.asarray(items), n_items)
        seen[g, : n[g]] = np.asarray(dense_subgoals(shown, counts, n_items))
    return true, seen, n


def oracle_episodes(models, agent, world, tables, transition, budget: Budget, key, tasks,
                    sequences):  # fmt: skip
    """[G] games of the greedy employee guided by the demonstration-subgoal oracle
    (`policies.demonstration_manager`) from the empty inventory, stepping `transition`,
    with the budget's subgoals, steps and acting options; an episode keeps the state it
    reached, as the world does. `sequences`: `demonstration_sequences`' output."""
    true, seen, n = (jnp.asarray(x) for x in sequences)
    employee = policies.employee_fn(models, agent, tables, greedy=True)
    options = acting(budget)

    def one(key, task, seen, true, n):
        manager = policies.demonstration_manager(models, tables, seen, true, n, task.goal)
        return rollout.manager_rollout(
            key, manager, employee, transition, core.reset(world, task), budget.subgoal_budget,
            budget.rollout_steps, True, sampled_retry=options["sampled_retry"],
        )  # fmt: skip

    keys_ = jax.random.split(key, tasks.goal.shape[0])
    return jax.jit(jax.vmap(one))(keys_, tasks, seen, true, n)


def missed_proposals(trace) -> cem.Starts:
    """The proposals of a batch of games ([G, S] `ManagerTrace`) that were made, parsed,
    not held when made and not reached, as employee starts: the inventory each was made
    from (and the one before), the subgoal, the task."""
    missed = np.asarray(trace.active & trace.ok & ~trace.reached & ~trace.already_held)
    game, slot = np.nonzero(missed)
    view = trace.view
    every = cem.Starts(prev_counts=view.prev_counts, counts=view.counts, seen=trace.seen,
                       true=trace.true, goal=view.goal, commands=view.commands)  # fmt: skip
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[game, slot]), every)


def recovery_games(dataset, world, n_games: int, seed: int, split: str = "train"):
    """(positions, `Task` batch) of the seeded `n_games` demonstrations of `split` whose
    games `recovery_starts` plays."""
    tasks = dataset[split].demos.tasks(world)
    index = split_index(int(tasks.goal.shape[0]), n_games, seed)
    return index, jax.tree.map(lambda x: x[index], tasks)


def recovery_starts(dataset, models, agent, world, tables, config: cem.CEMConfig,
                    budget: Budget, n_games: int, seed: int, key,
                    split: str = "train"):  # fmt: skip
    """Employee starts where the employee itself gets stuck: on `n_games` train
    demonstrations' tasks, the greedy employee guided by the demonstration-subgoal oracle
    in the CEM's own world (the EWM, `cem.world_transition`), and every subgoal it missed,
    from the inventory it was proposed at (`missed_proposals`). These are the states off
    the demonstrations that Φ0 does not hold: a subgoal after an earlier one was reached by
    another way, or the same subgoal again after a miss. Returns (starts, figures).
    `split`: another split's games (the held-out ones, to measure an employee there)."""
    index, games = recovery_games(dataset, world, n_games, seed, split)
    sequences = demonstration_sequences(dataset[split], index, world.n_items,
                                        budget.decomposition)  # fmt: skip
    transition = cem.world_transition(models, agent, world, tables, config)
    trace = oracle_episodes(models, agent, world, tables, transition, budget, key, games,
                            sequences)  # fmt: skip
    starts = missed_proposals(trace)
    made = int(np.asarray(trace.active & trace.ok).sum())
    figures = {
        "games": int(index.size),
        "oracle_success": float(np.asarray(trace.success).mean()),
        "proposals": made,
        "missed": int(starts.goal.shape[0]),
    }
    return starts, figures


def with_recovery(phi0: cem.Starts, recovery: cem.Starts, share: float, seed: int):
    """One start table in which `recovery` rows make up `share` of the rows (repeated or
    subsampled, seeded) and `phi0` the rest, so that CEM's uniform draw takes a recovery
    start with probability `share`. No recovery rows: `phi0` as it is."""
    n_recovery = int(recovery.goal.shape[0])
    if share <= 0 or n_recovery == 0:
        return phi0
    if not 0 < share < 1:
        raise ValueError(f"recovery share {share}: must lie in [0, 1)")
    n_phi0 = int(phi0.goal.shape[0])
    wanted = max(1, round(n_phi0 * share / (1 - share)))
    order = np.asarray(jax.random.permutation(jax.random.key(seed), n_recovery))
    pick = jnp.asarray(np.resize(order, wanted))
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b[pick]]), phi0, recovery)
