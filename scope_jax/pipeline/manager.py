"""Stage `manager`: manager imitation on the subgoal sequences of the run's decomposition.

One example per subgoal proposal: the state where the subtrajectory starts (with the
task's goal and commands) -> the subgoal text; the decoder is copied from the autoencoder.
Metrics: held-out token accuracy / exact match of the proposals.  Outputs: the manager's
parameters.
"""

from __future__ import annotations

import time

import numpy as np

from scope_jax import keys
from scope_jax.models.policy import init_decoder_from_autoencoder
from scope_jax.pipeline.batches import Gather, command_rows, rate, select, subset
from scope_jax.pipeline.budget import HELDOUT
from scope_jax.pipeline.graph import Stage, StageOutput
from scope_jax.pipeline.setup import load_trained
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.training import fit, make_training
from scope_jax.training.loops import evaluate, init_key
from scope_jax.world.compiled import default_world

NAME = "manager"


def manager_rows(cache: dict, split: str) -> np.ndarray:
    """Indices of the Φ rows where a subtrajectory starts (its first step): the states the
    manager proposes the next subgoal from."""
    trajectory, sub = cache[f"{split}__trajectory"], cache[f"{split}__subgoal_id"]
    first = np.ones(trajectory.shape[0], bool)
    first[1:] = (trajectory[1:] != trajectory[:-1]) | (sub[1:] != sub[:-1])
    return np.nonzero(first)[0]


def goal_text_ids(cache: dict, world, goals: np.ndarray) -> np.ndarray:
    position = np.full(world.n_items, -1, np.int64)
    position[np.asarray(world.goals)] = np.arange(len(np.asarray(world.goals)))
    return cache["goal_ids"][position[goals]]


def manager_data(cache: dict, split: str, world, max_commands: int, length: int) -> dict:
    rows = manager_rows(cache, split)
    latents = cache["latents"]
    subgoal = cache[f"{split}__subgoal_id"][rows]
    return {
        **command_rows(
            cache["command_latents"],
            cache[f"{split}__commands"][rows].astype(np.int32),
            max_commands,
        ),
        "goal": Gather(latents, goal_text_ids(cache, world, cache[f"{split}__goal"][rows])),
        "state_prev": Gather(latents, cache[f"{split}__state_prev_id"][rows]),
        "state": Gather(latents, cache[f"{split}__state_id"][rows]),
        "tokens": cache["texts"][subgoal, :length].astype(np.int32),
        "target_latent": Gather(latents, subgoal),
    }


def imitation_set(config, cache: dict, world, budget, stage_seed: int) -> dict:
    """The train rows the imitation manager learns from (the budget's seeded subset)."""
    c = config.manager
    train = manager_data(cache, "train", world, c.max_commands, c.max_len)
    return select(train, subset(len(train["tokens"]), budget.manager.examples, stage_seed))


def run(ctx, inputs, budget) -> StageOutput:
    ae, cache = inputs["autoencoder"], inputs["latents"]
    config, world = ctx.config, default_world()
    training = make_training(config.manager)
    stage_seed = ctx.seed_for(NAME)
    c, part = config.manager, budget.manager
    train = imitation_set(config, cache, world, budget, stage_seed)
    heldout = manager_data(cache, HELDOUT, world, c.max_commands, c.max_len)
    heldout = select(
        heldout,
        subset(len(heldout["tokens"]), budget.eval_examples, ctx.seed_for(NAME, keys.HELDOUT)),
    )
    fresh = training.model.init(init_key(stage_seed))
    start = training.state_from_params(
        init_decoder_from_autoencoder(fresh, ae, config.manager, config.autoencoder)
    )
    batch_size = min(c.batch_size, len(train["tokens"]))
    t0 = time.perf_counter()
    state, history = fit(
        training,
        train,
        epochs=part.epochs,
        seed=stage_seed,
        state=start,
        batch_size=batch_size,
        run_dir=ctx.folder(NAME),
        vocabulary=default_tokenizer().vocab,
        checkpoint_every=budget.checkpoint_every,
        progress=ctx.progress,
    )
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics = {
        "heldout_proposals": evaluate(training, state.params, heldout, 256),
        "train_examples": int(len(train["tokens"])),
        "epochs": part.epochs,
        "last_epoch": history[-1] if history else None,
        "train_examples_per_s": rate(history, batch_size, train_s),
        "seconds": {"train": train_s, "eval": time.perf_counter() - t0},
    }
    return StageOutput(state.params, metrics)


def load(ctx, inputs, budget):
    del inputs, budget
    return load_trained(ctx, NAME, ctx.config.manager)


STAGE = Stage(
    NAME,
    needs=("autoencoder", "latents"),
    part="manager",
    reads=("eval_examples",),
    run=run,
    load=load,
    model="manager",
    about=__doc__.splitlines()[0],
)
