"""The CEM loop both CEM stages run: resumable, one jitted iteration per step, measured
before and after in the true env.

A CEM stage checkpoints its whole `CEMState` (parameters, EMA, Adam state, replay buffer)
every `cem_checkpoint_every` iterations; iteration i's key is `fold_in(base key, i)`, so a
resumed run ends where an uninterrupted one would, bit for bit.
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

from scope_jax import interrupts, keys, parallel
from scope_jax.agents import cem
from scope_jax.pipeline.budget import Budget
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.training import restore_checkpoint, save_checkpoint
from scope_jax.training.checkpoint import CheckpointMismatchError, latest_checkpoint_step
from scope_jax.training.loops import CHECKPOINT_DIR, METRICS_FILE


def run_cem(
    folder: str,
    iteration,
    state: cem.CEMState,
    agent,
    starts,
    iterations: int,
    base_key,
    policy_config,
    vocabulary,
    checkpoint_every: int,
    identity: dict,
    desc: str,
    progress: bool = True,
    on_iteration=None,
    demos: cem.Tuples | None = None,
):
    """`iterations` CEM iterations (iteration i with key `fold_in(base_key, i)`), resuming
    from `<folder>/checkpoints` if one is there; returns (state, per-iteration records)."""
    os.makedirs(folder, exist_ok=True)
    directory = os.path.join(folder, CHECKPOINT_DIR)
    metrics_path = os.path.join(folder, METRICS_FILE)
    extra = {"cem": identity}
    if latest_checkpoint_step(directory) is not None:
        restored, found = restore_checkpoint(
            directory, state, config=policy_config, vocabulary=vocabulary
        )
        if found.get("cem") != identity:
            raise CheckpointMismatchError(
                f"the CEM checkpoint in {directory} was written by another run "
                f"({found.get('cem')}); this run is {identity}"
            )
        state = restored
        _keep_records_upto(metrics_path, int(state.iteration))
    # On a mesh (`parallel.use_mesh`) the state, agent and start table are replicated and
    # the iteration splits its rollouts over the devices itself; without one, they are
    # committed to the device, as the iteration's outputs are (`parallel.place`: else
    # the second iteration compiles the program again).
    mesh = parallel.current_mesh()
    state, agent, starts, demos = parallel.place((state, agent, starts, demos), mesh)
    step = jax.jit(iteration)
    history = _read_records(metrics_path)
    bar = tqdm(total=iterations, initial=int(state.iteration), disable=not progress, desc=desc)
    began = time.perf_counter()

    def save_reached():  # on Ctrl-C / SIGTERM: keep the iterations since the last checkpoint
        if int(state.iteration) % checkpoint_every:
            save_checkpoint(
                directory, state, config=policy_config, vocabulary=vocabulary, extra=extra
            )

    try:
        for i in interrupts.steps(range(int(state.iteration), iterations), save_reached):
            state, metrics = step(state, agent, jax.random.fold_in(base_key, i), starts, demos)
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
                save_checkpoint(
                    directory, state, config=policy_config, vocabulary=vocabulary, extra=extra
                )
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


def restore_cem(folder: str, state: cem.CEMState, policy_config, vocabulary) -> cem.CEMState:
    restored, _ = restore_checkpoint(
        os.path.join(folder, CHECKPOINT_DIR), state, config=policy_config, vocabulary=vocabulary
    )
    return restored


def imitation_tuples(data: dict, max_commands: int) -> cem.Tuples:
    """An imitation stage's train rows (`employee.imitation_set` / `manager.imitation_set`)
    as CEM tuples of weight 1: what `CEMConfig.demonstration_share` draws from."""
    every = np.arange(len(data["tokens"]))
    ids = data["commands"].ids
    commands = np.full((len(ids), max_commands), -1, np.int32)
    commands[:, : min(ids.shape[1], max_commands)] = ids[:, :max_commands]
    return cem.Tuples(
        goal=jnp.asarray(data["goal"][every], jnp.float32),
        state_prev=jnp.asarray(data["state_prev"][every], jnp.float32),
        state=jnp.asarray(data["state"][every], jnp.float32),
        commands=jnp.asarray(commands),
        tokens=jnp.asarray(data["tokens"], jnp.int32),
        weight=jnp.ones(len(every), jnp.float32),
    )


def cem_identity(config: cem.CEMConfig, iterations: int, seed: int) -> dict:
    return {"config": dataclasses.asdict(config), "iterations": iterations, "seed": seed}


@dataclasses.dataclass
class CEMRun:
    """What the two CEM stages share: measure before, iterate (resumably), measure after."""

    name: str
    role: str
    folder: str
    iterations: int
    seed: int  # the stage's training seed (in the checkpoint's identity)
    base_key: jax.Array  # iteration i runs with fold_in(base_key, i)
    policy_config: object
    cem_config: cem.CEMConfig
    budget: Budget
    progress: bool

    @classmethod
    def for_stage(cls, ctx, name: str, role: str, iterations: int, policy_config,
                  cem_config: cem.CEMConfig, budget: Budget) -> CEMRun:  # fmt: skip
        """The loop of stage `name` in the run `ctx`: its folder, seed and iteration key."""
        return cls(name, role, ctx.folder(name), iterations, ctx.seed_for(name),
                   ctx.key_for(name, keys.CEM_ITERATIONS), policy_config, cem_config, budget,
                   ctx.progress)  # fmt: skip

    def train(self, iteration, start_state, agent, starts, measure, figure: str, world: str,
              demos: cem.Tuples | None = None):  # fmt: skip
        t0 = time.perf_counter()
        before = measure(agent)
        eval_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        state, history = run_cem(
            self.folder,
            iteration,
            start_state,
            agent,
            starts,
            self.iterations,
            self.base_key,
            self.policy_config,
            default_tokenizer().vocab,
            self.budget.cem_checkpoint_every,
            cem_identity(self.cem_config, self.iterations, self.seed),
            self.name,
            self.progress,
            demos=demos,
        )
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
            f"{world}_success_first_last": first_last(history, "success"),
            "last_iteration": history[-1] if history else None,
            "seconds": {"train": train_s, "eval": eval_s},
            "iterations_per_s": len(history) / max(train_s, 1e-9),
        }
        return state, metrics


def first_last(history: list[dict], key: str, window: int = 5):
    """Mean of the first and of the last `window` iterations' figure."""
    if not history:
        return None
    values = [r[key] for r in history]
    return [float(np.mean(values[:window])), float(np.mean(values[-window:]))]
