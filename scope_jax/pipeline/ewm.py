"""Stage `ewm`: the employee world model's validity classifier.

Trained on a subset of the train split's recorded transitions, by default plus one random
action per recorded state (labelled by the strict symbolic step); metrics against the
strict step on held-out recorded transitions and held-out random actions.  Outputs: the
EWM's parameters and its acceptance threshold (`EWMBudget`: the random actions, the
invalid-class weight and the threshold's calibration are options).
The EWM reads (commands, two states, action) and never a subgoal, so its result does not
depend on the decomposition and variants of one dataset share it (`run.link_shared`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

from scope_jax import keys
from scope_jax.models.ewm import EWMInputs, calibrate_threshold
from scope_jax.pipeline import metrics as M
from scope_jax.pipeline.batches import Gather, command_rows, rate, select, subset
from scope_jax.pipeline.budget import HELDOUT
from scope_jax.pipeline.graph import RESULT, Stage, StageOutput
from scope_jax.pipeline.setup import restore_params
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.training import fit, make_training

NAME = "ewm"


def ewm_data(cache: dict, split: str, which: str, max_commands: int) -> dict:
    """EWM examples of a split: `which` is "recorded", "random" or "both" (recorded then
    random, one random action per recorded state)."""
    latents = cache["latents"]
    parts = []
    for kind in ("recorded", "random") if which == "both" else (which,):
        action = (
            cache[f"{split}__action_id"]
            if kind == "recorded"
            else cache[f"{split}__random_action_id"]
        )
        valid = cache[f"{split}__valid"] if kind == "recorded" else cache[f"{split}__random_valid"]
        parts.append(
            (
                cache[f"{split}__state_prev_id"],
                cache[f"{split}__state_id"],
                action,
                cache[f"{split}__commands"],
                valid,
            )
        )
    sp, s, a, c, v = (np.concatenate(x) for x in zip(*parts, strict=True))
    return {
        **command_rows(cache["command_latents"], c.astype(np.int32), max_commands),
        "state_prev": Gather(latents, sp),
        "state": Gather(latents, s),
        "action": Gather(latents, a),
        "valid": v.astype(bool),
    }


def ewm_logits(ewm, params, data: dict, batch: int = 256) -> np.ndarray:
    """The EWM's validity logits of every example of `data`."""
    n = len(data["valid"])
    out = []
    for start in range(0, n, batch):
        rows = {k: np.asarray(v[start : start + batch]) for k, v in data.items() if k != "valid"}
        out.append(np.asarray(ewm.logit(params, EWMInputs.from_batch(rows))))
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def ewm_predict(ewm, params, data: dict, batch: int = 256) -> np.ndarray:
    return ewm_logits(ewm, params, data, batch) >= 0


def _config(ctx, budget, train_valid):
    """The EWM's model config with the budget's invalid-class weight ("balanced": the
    valid / invalid ratio of the training examples `train_valid`)."""
    weight = budget.ewm.invalid_weight
    if weight == "balanced":
        n_invalid = max(int((~train_valid).sum()), 1)
        weight = float(train_valid.sum()) / n_invalid
    return dataclasses.replace(ctx.config.ewm, invalid_weight=float(weight))


def _make_training(config, n_examples: int):
    """The training of `config` over `n_examples` (one schedule step per batch)."""
    return make_training(config, max(n_examples // config.batch_size, 1))


def _training(ctx, budget, latents):
    which = "both" if budget.ewm.random_actions else "recorded"
    train = ewm_data(latents, "train", which, ctx.config.ewm.max_commands)
    index = subset(len(train["valid"]), budget.ewm.examples, ctx.seed_for(NAME))
    train = select(train, index)
    config = _config(ctx, budget, np.asarray(train["valid"]))
    return _make_training(config, len(index)), train


def run(ctx, inputs, budget) -> StageOutput:
    latents = inputs["latents"]
    config = ctx.config
    tokenizer = default_tokenizer()
    training, train = _training(ctx, budget, latents)
    held_seed = ctx.seed_for(NAME, keys.HELDOUT)
    held = {
        kind: select(d, subset(len(d["valid"]), budget.eval_examples, held_seed))
        for kind in ("recorded", "random")
        for d in [ewm_data(latents, HELDOUT, kind, config.ewm.max_commands)]
    }
    t0 = time.perf_counter()
    state, history = fit(
        training,
        train,
        epochs=budget.ewm.epochs,
        seed=ctx.seed_for(NAME),
        run_dir=ctx.folder(NAME),
        vocabulary=tokenizer.vocab,
        checkpoint_every=budget.checkpoint_every,
        eval_data=select(held["recorded"], np.arange(min(512, len(held["recorded"]["valid"])))),
        progress=ctx.progress,
    )
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    logits = {kind: ewm_logits(training.model, state.params, d) for kind, d in held.items()}
    metrics = {
        f"heldout_{kind}": M.validity_metrics(logits[kind] >= 0, d["valid"])
        for kind, d in held.items()
    }
    threshold = 0.0
    if budget.ewm.calibrate:
        # Calibrated on the held-out demonstrations' own transitions: the distribution the
        # paper's EWM is trained on; the figures below it are on the same rows, so the
        # employee's milestone (its own actions) is the unbiased check.
        recorded = np.asarray(held["recorded"]["valid"])
        threshold = calibrate_threshold(logits["recorded"], recorded, budget.ewm.max_false_reject)
        metrics["calibrated"] = {
            f"heldout_{kind}": M.validity_metrics(logits[kind] > threshold, d["valid"])
            for kind, d in held.items()
        }
    metrics |= {
        "threshold": threshold,
        "invalid_weight": training.config.invalid_weight,
        "train_examples": int(len(train["valid"])),
        "train_invalid_share": float(1 - train["valid"].mean()),
        "epochs": budget.ewm.epochs,
        "last_epoch": history[-1] if history else None,
        "train_examples_per_s": rate(history, training.config.batch_size, train_s),
        "seconds": {"train": train_s, "eval": time.perf_counter() - t0},
    }
    return StageOutput({"params": state.params, "threshold": threshold}, metrics)


def load(ctx, inputs, budget):
    del inputs, budget
    # The config (its class weight) and the schedule length the checkpoint was made with
    # are in the stage's result: no need to rebuild the training set to learn them.
    with open(os.path.join(ctx.folder(NAME), RESULT)) as fp:
        metrics = json.load(fp)["metrics"]
    config = dataclasses.replace(ctx.config.ewm, invalid_weight=float(metrics["invalid_weight"]))
    training = _make_training(config, int(metrics["train_examples"]))
    params = restore_params(
        ctx.folder(NAME), training, default_tokenizer().vocab, ctx.seed_for(NAME)
    )
    return {"params": params, "threshold": float(metrics.get("threshold", 0.0))}


STAGE = Stage(
    NAME,
    needs=("latents",),
    part="ewm",
    reads=("eval_examples",),
    run=run,
    load=load,
    model="ewm",
    independent_of=("decomposition",),
    about=__doc__.splitlines()[0],
)
