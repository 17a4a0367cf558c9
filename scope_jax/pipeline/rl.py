"""The pipeline's learning stages after imitation (SPEC.md §4 steps 4-7):

    employee_cem  -> manager -> manager_cem

* `train_employee_cem`: CEM in the EWM from train Φ0 starts (`agents.cem`), starting from
  the imitation employee; before/after: greedy subgoal success from held-out Φ0 starts in
  the true env (starts that already hold their subgoal are left out).
* `train_manager`: imitation on the f_dc subgoal sequences (one example per subgoal
  proposal: the state where the subtrajectory starts -> the subgoal text).
* `train_manager_cem`: CEM in the MWM (each subgoal one employee episode in the EWM) over
  train tasks; before/after: ultimate success of the whole agent on held-out games in the
  true env.

Each writes `<out>/<stage>/` like the earlier stages (`stages.py`): a checkpoint, a
`metrics.jsonl` and, last, `result.json`. A CEM stage checkpoints its whole `CEMState`
(parameters, EMA, Adam state, replay buffer) every `cem_checkpoint_every` iterations;
iteration i's key is `fold_in(stage key, i)`, so a resumed run ends where an uninterrupted
one would, bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from scope_jax import interrupts, parallel
from scope_jax.agents import cem, policies
from scope_jax.agents.rollout import held
from scope_jax.data.subgoals import shown_to_true
from scope_jax.evaluation.hierarchical import summarize
from scope_jax.models.policy import init_decoder_from_autoencoder
from scope_jax.pipeline import metrics as M
from scope_jax.pipeline import stages as S
from scope_jax.training import fit, make_training, restore_checkpoint, save_checkpoint
from scope_jax.training.checkpoint import CheckpointMismatchError, latest_checkpoint_step
from scope_jax.training.loops import CHECKPOINT_DIR, METRICS_FILE, evaluate, init_key

DEFAULT_BUDGET = S.Budget()


def _frozen_params(config, dataset, out, seed, budget):
    """The autoencoder, EWM and latent cache (finished stages are loaded, not rerun)."""
    ae = S.train_autoencoder(config, dataset, out, seed, budget, progress=False).params
    cache = S.cache_latents(config, dataset, out, seed, budget, progress=False).params
    ewm = S.train_ewm(config, dataset, out, seed, budget, progress=False).params
    return ae, ewm, cache


def _width(config, *command_arrays) -> int:
    n = max(int((np.asarray(c) >= 0).sum(-1).max(initial=0)) for c in command_arrays)
    return S.command_width(n, config.employee.max_commands)


def _agent(ae, ewm, cache, employee=None, manager=None) -> policies.AgentParams:
    return policies.AgentParams(autoencoder=ae, ewm=ewm, employee=employee, manager=manager,
                                command_latents=jnp.asarray(cache["command_latents"]))  # fmt: skip


# ---------------------------------------------------------------------------------------
# The CEM loop: resumable, one jitted iteration per step
# ---------------------------------------------------------------------------------------


def run_cem(folder: str, iteration, state: cem.CEMState, agent, starts, iterations: int,
            seed: int, policy_config, vocabulary, checkpoint_every: int, identity: dict,
            desc: str, progress: bool = True, on_iteration=None):  # fmt: skip
    """`iterations` CEM iterations, resuming from `<folder>/checkpoints` if one is there;
    returns (state, per-iteration records)."""
    os.makedirs(folder, exist_ok=True)
    directory = os.path.join(folder, CHECKPOINT_DIR)
    metrics_path = os.path.join(folder, METRICS_FILE)
    extra = {"cem": identity}
    if latest_checkpoint_step(directory) is not None:
        restored, found = restore_checkpoint(directory, state, config=policy_config,
                                             vocabulary=vocabulary)  # fmt: skip
        if found.get("cem") != identity:
            raise CheckpointMismatchError(
                f"the CEM checkpoint in {directory} was written by another run "
                f"({found.get('cem')}); this run is {identity}"
            )
        state = restored
        _keep_records_upto(metrics_path, int(state.iteration))
    # On a mesh (`parallel.use_mesh`) the state, agent and start table are replicated and
    # the iteration splits its rollouts over the devices itself.
    mesh = parallel.current_mesh()
    state, agent, starts = parallel.replicate((state, agent, starts), mesh)
    step = jax.jit(iteration)
    base = jax.random.fold_in(jax.random.key(seed), 7919)
    history = _read_records(metrics_path)
    bar = tqdm(total=iterations, initial=int(state.iteration), disable=not progress, desc=desc)
    began = time.perf_counter()

    def save_reached():  # on Ctrl-C / SIGTERM: keep the iterations since the last checkpoint
        if int(state.iteration) % checkpoint_every:
            save_checkpoint(directory, state, config=policy_config, vocabulary=vocabulary,
                            extra=extra)  # fmt: skip

    try:
        for i in interrupts.steps(range(int(state.iteration), iterations), save_reached):
            state, metrics = step(state, agent, jax.random.fold_in(base, i), starts)
            record = {"iteration": i + 1, **{k: _scalar(v) for k, v in metrics.items()}}
            record["elapsed_s"] = time.perf_counter() - began
            if on_iteration is not None:
                record |= on_iteration(i + 1, state) or {}
            history.append(record)
            with open(metrics_path, "a") as fp:
                fp.write(json.dumps(record) + "\n")
            bar.update(1)
            bar.set_postfix(success=f"{record['success']:.3f}", refresh=False)
            if (i + 1) % checkpoint_every == 0 or i + 1 == iterations:
                save_checkpoint(directory, state, config=policy_config,
                                vocabulary=vocabulary, extra=extra)  # fmt: skip
    finally:
        bar.close()
    return state, history


def _scalar(value):
    value = np.asarray(value)
    return value.item() if value.dtype != bool else bool(value)


def _read_records(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as fp:
        return [json.loads(line) for line in fp if line.strip()]


def _keep_records_upto(path: str, iteration: int) -> None:
    records = [r for r in _read_records(path) if r["iteration"] <= iteration]
    with open(path, "w") as fp:
        fp.writelines(json.dumps(r) + "\n" for r in records)


def _restore_cem(folder: str, state: cem.CEMState, policy_config, vocabulary) -> cem.CEMState:
    restored, _ = restore_checkpoint(os.path.join(folder, CHECKPOINT_DIR), state,
                                     config=policy_config, vocabulary=vocabulary)  # fmt: skip
    return restored


def _cem_identity(config: cem.CEMConfig, iterations: int, seed: int) -> dict:
    return {"config": dataclasses.asdict(config), "iterations": iterations, "seed": seed}


# ---------------------------------------------------------------------------------------
# Stage 5: employee CEM in the EWM
# ---------------------------------------------------------------------------------------


def _employee_starts(starts_tuple) -> cem.Starts:
    prev, state, seen, true, rows, _ = starts_tuple
    return cem.Starts(prev_counts=held(prev), counts=held(state), seen=seen, true=true,
                      goal=state.task.goal, commands=state.task.commands)  # fmt: skip


def employee_subgoal_success(models, agent, tables, world, starts: cem.Starts, key,
                             max_steps: int) -> dict:  # fmt: skip
    """Greedy employee episodes from `starts` in the true env: subgoal success & co."""
    from scope_jax.env import core
    from scope_jax.env.types import Task

    def state_of(counts, goal, commands):
        task = Task(goal=goal, commands=commands, n_commands=jnp.sum(commands >= 0))
        return core.state_from_counts(world, task, counts)

    make = jax.vmap(state_of)
    prev = make(starts.prev_counts, starts.goal, starts.commands)
    state = make(starts.counts, starts.goal, starts.commands)
    trace = M.employee_env_rollouts(models, agent, tables, world, prev, state, starts.seen,
                                    starts.true, key, greedy=True, max_steps=max_steps)  # fmt: skip
    steps = np.asarray(trace.steps)
    return {
        "starts": int(steps.shape[0]),
        "subgoal_success": float(np.asarray(trace.reached).mean()),
        "env_steps_mean": float(steps.mean()),
        "invalid_rate": float(np.asarray(trace.invalid).sum() / max(steps.sum(), 1)),
    }


def heldout_key(seed: int, stage: str):
    """The key a stage measures its held-out figures with (the same before and after)."""
    return jax.random.fold_in(jax.random.key(seed), 100 + S._STAGE_DOMAIN[stage])


def heldout_employee_starts(dataset, world, seed: int, budget: S.Budget) -> cem.Starts:
    """The held-out Phi0 starts the employee's subgoal success is measured on."""
    return _employee_starts(S._phi0_starts(
        dataset, world, budget.eval_starts, seed, S.HELDOUT, budget.decomposition,
        exclude_held=True,
    ))  # fmt: skip


def heldout_games(dataset, world, seed: int, budget: S.Budget) -> cem.TaskStarts:
    """The held-out games the manager's ultimate success is measured on."""
    return split_tasks(dataset, S.HELDOUT, world, budget.eval_games, seed)


def train_employee_cem(config, dataset, out: str, seed: int, budget: S.Budget = DEFAULT_BUDGET,
                       progress: bool = True) -> S.StageResult:  # fmt: skip
    name = "employee_cem"
    config = S.pipeline_config(config)
    folder = os.path.join(out, name)
    identity = S._identity(name, config, dataset, seed, budget, config.employee)
    tokenizer, world = S._tokenizer(), S._world()
    tables = tokenizer.tables
    began = time.perf_counter()
    ae, ewm, cache = _frozen_params(config, dataset, out, seed, budget)
    imitation = S.train_employee(config, dataset, out, seed, budget, progress=False).params
    stage_seed = S._stage_seed(seed, name)
    train_starts = _employee_starts(S._phi0_starts(
        dataset, world, budget.cem_starts, stage_seed, "train", budget.decomposition,
        exclude_held=True,
    ))  # fmt: skip
    held_starts = heldout_employee_starts(dataset, world, seed, budget)
    models = S._rollout_models(config, _width(config, train_starts.commands,
                                              held_starts.commands))  # fmt: skip
    cem_config = budget.employee_cem
    init, iteration = cem.make_iteration(
        models, world, tables, cem_config, "employee", mesh=parallel.current_mesh()
    )
    start_state = init(imitation)
    done = S._finished(folder, identity)
    if done is not None:
        state = _restore_cem(folder, start_state, config.employee, tokenizer.vocab)
        return S.StageResult(name, done["metrics"], done["wall_s"], True, state.ema)
    os.makedirs(folder, exist_ok=True)
    agent = _agent(ae, ewm, cache, employee=imitation)
    eval_key = heldout_key(seed, name)

    def measure(agent):
        return employee_subgoal_success(models, agent, tables, world, held_starts, eval_key,
                                        budget.rollout_steps)  # fmt: skip

    run = _CEMRun(name, "employee", folder, identity, began, budget.employee_cem_iterations,
                  stage_seed, config.employee, cem_config, budget, progress)  # fmt: skip
    state, metrics = run.train(iteration, start_state, agent, train_starts, measure,
                               "subgoal_success", "ewm")  # fmt: skip
    metrics["train_starts"] = int(train_starts.goal.shape[0])
    return run.finish(metrics, state)


@dataclasses.dataclass
class _CEMRun:
    """What the two CEM stages share: measure before, iterate (resumably), measure after,
    write the result."""

    name: str
    role: str
    folder: str
    identity: dict
    began: float
    iterations: int
    seed: int
    policy_config: object
    cem_config: cem.CEMConfig
    budget: S.Budget
    progress: bool

    def train(self, iteration, start_state, agent, starts, measure, figure: str, world: str):
        t0 = time.perf_counter()
        before = measure(agent)
        eval_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        state, history = run_cem(
            self.folder, iteration, start_state, agent, starts, self.iterations, self.seed,
            self.policy_config, S._tokenizer().vocab, self.budget.cem_checkpoint_every,
            _cem_identity(self.cem_config, self.iterations, self.seed), self.name,
            self.progress,
        )  # fmt: skip
        train_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        after = measure(agent.replace(**{self.role: state.ema}))
        eval_s += time.perf_counter() - t0
        metrics = {
            "heldout_true_env_before": before,
            "heldout_true_env_after": after,
            f"{figure}_gain": after[figure] - before[figure],
            "iterations": self.iterations,
            # The figure inside the world model the rollouts ran in (EWM or MWM).
            f"{world}_success_first_last": _first_last(history, "success"),
            "last_iteration": history[-1] if history else None,
            "seconds": {"train": train_s, "eval": eval_s},
            "iterations_per_s": len(history) / max(train_s, 1e-9),
        }
        return state, metrics

    def finish(self, metrics: dict, state: cem.CEMState) -> S.StageResult:
        wall = time.perf_counter() - self.began
        S._write_result(self.folder, self.identity, metrics, wall)
        return S.StageResult(self.name, metrics, wall, False, state.ema)


def _first_last(history: list[dict], key: str, window: int = 5):
    """Mean of the first and of the last `window` iterations' figure."""
    if not history:
        return None
    values = [r[key] for r in history]
    return [float(np.mean(values[:window])), float(np.mean(values[-window:]))]


# ---------------------------------------------------------------------------------------
# Stage 6: manager imitation on the f_dc subgoal sequences
# ---------------------------------------------------------------------------------------


def manager_rows(cache: dict, split: str) -> np.ndarray:
    """Indices of the Φ rows where a subtrajectory starts (its first step): the states the
    manager proposes the next subgoal from."""
    trajectory, sub = cache[f"{split}__trajectory"], cache[f"{split}__subgoal_id"]
    first = np.ones(trajectory.shape[0], bool)
    first[1:] = (trajectory[1:] != trajectory[:-1]) | (sub[1:] != sub[:-1])
    return np.nonzero(first)[0]


def _goal_text_ids(cache: dict, world, goals: np.ndarray) -> np.ndarray:
    position = np.full(world.n_items, -1, np.int64)
    position[np.asarray(world.goals)] = np.arange(len(np.asarray(world.goals)))
    return cache["goal_ids"][position[goals]]


def _manager_data(cache: dict, split: str, world, max_commands: int, length: int) -> dict:
    rows = manager_rows(cache, split)
    latents = cache["latents"]
    subgoal = cache[f"{split}__subgoal_id"][rows]
    return {
        **S._command_rows(cache["command_latents"],
                          cache[f"{split}__commands"][rows].astype(np.int32), max_commands),
        "goal": S.Gather(latents, _goal_text_ids(cache, world, cache[f"{split}__goal"][rows])),
        "state_prev": S.Gather(latents, cache[f"{split}__state_prev_id"][rows]),
        "state": S.Gather(latents, cache[f"{split}__state_id"][rows]),
        "tokens": cache["texts"][subgoal, :length].astype(np.int32),
        "target_latent": S.Gather(latents, subgoal),
    }  # fmt: skip


def train_manager(config, dataset, out: str, seed: int, budget: S.Budget = DEFAULT_BUDGET,
                  progress: bool = True) -> S.StageResult:  # fmt: skip
    name = "manager"
    config = S.pipeline_config(config)
    folder = os.path.join(out, name)
    identity = S._identity(name, config, dataset, seed, budget, config.manager)
    tokenizer, world = S._tokenizer(), S._world()
    began = time.perf_counter()
    ae, _, cache = _frozen_params(config, dataset, out, seed, budget)
    training = make_training(config.manager)
    stage_seed = S._stage_seed(seed, name)
    done = S._finished(folder, identity)
    if done is not None:
        params = S._restore_params(folder, training, tokenizer.vocab, stage_seed)
        return S.StageResult(name, done["metrics"], done["wall_s"], True, params)
    os.makedirs(folder, exist_ok=True)
    c = config.manager
    train = _manager_data(cache, "train", world, c.max_commands, c.max_len)
    train = S._select(train, S._subset(len(train["tokens"]), budget.manager_examples, stage_seed))
    heldout = _manager_data(cache, S.HELDOUT, world, c.max_commands, c.max_len)
    heldout = S._select(heldout, S._subset(len(heldout["tokens"]), budget.eval_examples, seed))
    fresh = training.model.init(init_key(stage_seed))
    start = training.state_from_params(
        init_decoder_from_autoencoder(fresh, ae, config.manager, config.autoencoder)
    )
    batch_size = min(c.batch_size, len(train["tokens"]))
    t0 = time.perf_counter()
    state, history = fit(
        training, train, epochs=budget.manager_epochs, seed=stage_seed, state=start,
        batch_size=batch_size, run_dir=folder, vocabulary=tokenizer.vocab,
        checkpoint_every=budget.checkpoint_every, progress=progress,
    )  # fmt: skip
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics = {
        "heldout_proposals": evaluate(training, state.params, heldout, 256),
        "train_examples": int(len(train["tokens"])),
        "epochs": budget.manager_epochs,
        "last_epoch": history[-1] if history else None,
        "train_examples_per_s": S._rate(history, batch_size, train_s),
        "seconds": {"train": train_s, "eval": time.perf_counter() - t0},
    }
    wall = time.perf_counter() - began
    S._write_result(folder, identity, metrics, wall)
    return S.StageResult(name, metrics, wall, False, state.params)


# ---------------------------------------------------------------------------------------
# Stage 7: manager CEM in the MWM
# ---------------------------------------------------------------------------------------


def split_tasks(dataset, split: str, world, n: int | None = None, seed: int = 0):
    """A seeded subset (all when n is None) of a split's task instances as `TaskStarts`."""
    tasks = dataset[split].demos.tasks(world)
    total = int(tasks.goal.shape[0])
    index = np.arange(total) if n is None else S._subset(total, n, seed)
    return cem.TaskStarts(goal=tasks.goal[index], commands=tasks.commands[index])


def hierarchical_success(models, agent, world, tables, tasks: cem.TaskStarts, key, budget):
    """Greedy manager and employee in the true env on `tasks`: the paper's metrics."""
    from scope_jax.pipeline.final_eval import agent_evaluate, as_task

    evaluate = agent_evaluate(models, world, tables, budget.subgoal_budget, budget.rollout_steps,
                              budget.decomposition)  # fmt: skip
    return summarize(evaluate(agent, key, as_task(tasks)))


def train_manager_cem(config, dataset, out: str, seed: int, budget: S.Budget = DEFAULT_BUDGET,
                      progress: bool = True) -> S.StageResult:  # fmt: skip
    name = "manager_cem"
    config = S.pipeline_config(config)
    folder = os.path.join(out, name)
    identity = S._identity(name, config, dataset, seed, budget, config.manager)
    tokenizer, world = S._tokenizer(), S._world()
    tables = tokenizer.tables
    began = time.perf_counter()
    ae, ewm, cache = _frozen_params(config, dataset, out, seed, budget)
    employee = train_employee_cem(config, dataset, out, seed, budget, progress=False).params
    imitation = train_manager(config, dataset, out, seed, budget, progress=False).params
    stage_seed = S._stage_seed(seed, name)
    train_tasks = split_tasks(dataset, "train", world, budget.cem_tasks, stage_seed)
    held_tasks = heldout_games(dataset, world, seed, budget)
    models = S._rollout_models(config, _width(config, train_tasks.commands, held_tasks.commands))
    cem_config = dataclasses.replace(budget.manager_cem, max_steps=budget.rollout_steps,
                                     subgoal_budget=budget.subgoal_budget)  # fmt: skip
    init, iteration = cem.make_iteration(
        models, world, tables, cem_config, "manager", mesh=parallel.current_mesh(),
        shown_to_true=shown_to_true(budget.decomposition, world.n_items),
    )  # fmt: skip
    start_state = init(imitation)
    done = S._finished(folder, identity)
    if done is not None:
        state = _restore_cem(folder, start_state, config.manager, tokenizer.vocab)
        return S.StageResult(name, done["metrics"], done["wall_s"], True, state.ema)
    os.makedirs(folder, exist_ok=True)
    agent = _agent(ae, ewm, cache, employee=employee, manager=imitation)
    eval_key = heldout_key(seed, name)

    def measure(agent):
        return hierarchical_success(models, agent, world, tables, held_tasks, eval_key, budget)

    run = _CEMRun(name, "manager", folder, identity, began, budget.manager_cem_iterations,
                  stage_seed, config.manager, cem_config, budget, progress)  # fmt: skip
    state, metrics = run.train(iteration, start_state, agent, train_tasks, measure, "success",
                               "mwm")  # fmt: skip
    metrics["train_tasks"] = int(train_tasks.goal.shape[0])
    return run.finish(metrics, state)
