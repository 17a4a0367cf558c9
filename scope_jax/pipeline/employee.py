"""Stage `employee`: employee imitation (BC) on Φ from cached latents, the decoder copied from
the autoencoder.

Metrics: held-out token accuracy / exact match; the imitation employee's subgoal success
from held-out Φ0 starts in the true env (<= `rollout_steps` steps, per decoding in
`rollout_modes`); the EWM's accuracy on the actions this employee executed, and how often
an EWM replay of the same actions leaves the true env's state.  Outputs: the employee's
parameters.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax import keys
from scope_jax.agents import policies
from scope_jax.agents.rollout import held
from scope_jax.data.types import Dataset
from scope_jax.env.types import ActionKind
from scope_jax.errors import ConfigError
from scope_jax.models.config import ModelsConfig
from scope_jax.models.ewm import EWMInputs
from scope_jax.models.policy import init_decoder_from_autoencoder
from scope_jax.pipeline import metrics as M
from scope_jax.pipeline.batches import Gather, command_rows, rate, select, subset
from scope_jax.pipeline.budget import HELDOUT, Budget
from scope_jax.pipeline.graph import Stage, StageOutput
from scope_jax.pipeline.setup import load_trained, rollout_models
from scope_jax.pipeline.starts import phi0_starts
from scope_jax.text.parse import parse_action
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.training import fit, make_training
from scope_jax.training.loops import evaluate, init_key
from scope_jax.world.compiled import default_world

NAME = "employee"


def employee_data(cache: dict, split: str, max_commands: int, action_length: int) -> dict:
    latents = cache["latents"]
    return {
        **command_rows(
            cache["command_latents"], cache[f"{split}__commands"].astype(np.int32), max_commands
        ),
        "goal": Gather(latents, cache[f"{split}__subgoal_id"]),
        "state_prev": Gather(latents, cache[f"{split}__state_prev_id"]),
        "state": Gather(latents, cache[f"{split}__state_id"]),
        "tokens": cache["texts"][cache[f"{split}__action_id"], :action_length].astype(np.int32),
        # The autoencoder's latent of the target action (the latent-matching term's target).
        "target_latent": Gather(latents, cache[f"{split}__action_id"]),
    }


def imitation_set(config: ModelsConfig, cache: dict, budget: Budget, stage_seed: int) -> dict:
    """The train rows the imitation employee learns from (the budget's seeded subset)."""
    train = employee_data(cache, "train", config.employee.max_commands, config.employee.max_len)
    return select(train, subset(len(train["tokens"]), budget.employee.examples, stage_seed))


def employee_milestones(
    config: ModelsConfig,
    dataset: Dataset,
    employee_params,
    ae_params,
    ewm_params,
    command_latents,
    budget: Budget,
    seed: int,
    ewm_threshold: float = 0.0,
) -> dict:
    """The rollout figures of the employee stage (see the module docstring).  The EWM is
    judged at `ewm_threshold`, the acceptance threshold the world models roll out with."""
    tables, world = default_tokenizer().tables, default_world()
    prev, state, seen, true, rows, replayed_ok = phi0_starts(
        dataset,
        world,
        budget.eval_starts,
        keys.seed_for(seed, NAME, keys.HELDOUT),
        decomposition=budget.decomposition,
    )
    width = int(np.asarray(rows["commands"]).shape[1])
    models = rollout_models(config, width)
    params = policies.AgentParams(
        autoencoder=ae_params,
        ewm=ewm_params,
        employee=employee_params,
        manager=None,
        command_latents=jnp.asarray(command_latents),
    )
    key = keys.key_for(seed, NAME, keys.MEASURE)
    out = {"phi0_starts": int(seen.shape[0]), "phi0_replay_matches_dataset": replayed_ok}
    unknown = [m for m in budget.employee.rollout_modes if m not in ("greedy", "sampled")]
    if unknown:
        raise ConfigError(f"unknown rollout mode(s) {unknown}; valid: greedy, sampled")
    for mode in budget.employee.rollout_modes:
        greedy = mode == "greedy"
        trace = M.employee_env_rollouts(
            models,
            params,
            tables,
            world,
            prev,
            state,
            seen,
            true,
            key,
            greedy=greedy,
            max_steps=budget.rollout_steps,
            sampled_retry=budget.sampled_retry,
        )
        active = np.asarray(trace.active)
        steps = np.asarray(trace.steps)
        not_held = ~np.all(np.asarray(held(state)) >= np.asarray(true), -1)
        entry = {
            "subgoal_success": float(np.asarray(trace.reached).mean()),
            # The starts that do not hold their subgoal yet: where the employee must act.
            "subgoal_success_not_held": float(np.asarray(trace.reached)[not_held].mean())
            if not_held.any()
            else None,
            "env_steps_mean": float(steps.mean()),
            "invalid_rate": float(np.asarray(trace.invalid).sum() / max(steps.sum(), 1)),
            "already_reached_at_start": float(
                np.mean(np.all(np.asarray(held(state)) >= np.asarray(true), -1))
            ),
        }
        # The EWM on this employee's executed actions, in the true states they met.
        counts = np.asarray(trace.view.counts)[active]
        tokens = np.asarray(trace.tokens)[active]
        episode = np.nonzero(active)[0]  # the episode of each executed step
        task = jax.tree.map(lambda x, e=episode: np.asarray(x)[e], state.task)
        strict = M.strict_validity(world, task, counts, tokens, tables)
        predicted = _ewm_on_views(models, params, tables, trace, active, ewm_threshold)
        entry["ewm_vs_strict_env"] = M.validity_metrics(predicted, strict)
        entry["ewm_vs_true_env"] = M.validity_metrics(predicted, np.asarray(trace.valid)[active])
        # The world model as the presets roll it out (`ewm_valid_if_applied`): an action is
        # valid when the network accepts it and the strict rules can apply it.
        entry["ewm_gated_vs_true_env"] = M.validity_metrics(
            predicted & strict, np.asarray(trace.valid)[active]
        )
        replay = M.ewm_replay(models, params, tables, world, prev, state, trace, ewm_threshold)
        entry["ewm_replay_divergence"] = float(replay["diverged"].mean())
        entry["ewm_threshold"] = float(ewm_threshold)
        out[f"employee_{mode}"] = entry
    return out


def _ewm_on_views(models, params, tables, trace, active, threshold: float) -> np.ndarray:
    """EWM validity decisions for the executed steps, from the states the employee saw."""

    def one(view, tokens):
        inputs = policies.employee_inputs(models, params, tables, view)
        ewm_inputs = EWMInputs(
            commands=inputs.commands,
            command_mask=inputs.command_mask,
            state_prev=inputs.state_prev,
            state=inputs.state,
            action=policies.encode_tokens(models, params, tokens),
        )
        parseable = parse_action(tables, tokens).kind
        ok = (parseable == ActionKind.GET) | (parseable == ActionKind.CRAFT)
        return (models.ewm.logit(params.ewm, ewm_inputs) > threshold) & ok

    flat = jax.tree.map(lambda x: np.asarray(x)[active], trace.view)
    tokens = np.asarray(trace.tokens)[active]
    return np.asarray(jax.jit(jax.vmap(one))(flat, tokens))


def run(ctx, inputs, budget) -> StageOutput:
    ae_params, ewm_params, cache = inputs["autoencoder"], inputs["ewm"]["params"], inputs["latents"]
    config = ctx.config
    training = make_training(config.employee)
    stage_seed = ctx.seed_for(NAME)
    held_seed = ctx.seed_for(NAME, keys.HELDOUT)
    max_commands = config.employee.max_commands
    part = budget.employee
    train = imitation_set(config, cache, budget, stage_seed)
    heldout = employee_data(cache, HELDOUT, max_commands, config.employee.max_len)
    heldout = select(heldout, subset(len(heldout["tokens"]), budget.eval_examples, held_seed))
    fresh = training.model.init(init_key(stage_seed))
    start = training.state_from_params(
        init_decoder_from_autoencoder(fresh, ae_params, config.employee, config.autoencoder)
    )
    batch_size = min(config.employee.batch_size, len(train["tokens"]))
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
        eval_data=select(heldout, np.arange(min(256, len(heldout["tokens"])))),
        progress=ctx.progress,
    )
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics: dict = {"heldout_phi": evaluate(training, state.params, heldout)}
    eval_phi_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics |= employee_milestones(
        config,
        ctx.dataset,
        state.params,
        ae_params,
        ewm_params,
        cache["command_latents"],
        budget,
        ctx.seed,
        ewm_threshold=inputs["ewm"]["threshold"],
    )
    metrics |= {
        "train_examples": int(len(train["tokens"])),
        "epochs": part.epochs,
        "last_epoch": history[-1] if history else None,
        "train_examples_per_s": rate(history, batch_size, train_s),
        "seconds": {"train": train_s, "eval_phi": eval_phi_s, "rollouts": time.perf_counter() - t0},
    }
    return StageOutput(state.params, metrics)


def load(ctx, inputs, budget):
    del inputs, budget
    return load_trained(ctx, NAME, ctx.config.employee)


STAGE = Stage(
    NAME,
    needs=("autoencoder", "latents", "ewm"),
    part="employee",
    reads=("eval_examples", "eval_starts", "rollout_steps"),
    run=run,
    load=load,
    model="employee",
    about=__doc__.splitlines()[0],
)
