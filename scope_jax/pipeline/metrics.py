"""Evaluation functions of the training pipeline, the figures its stages report.

Pure numpy where the inputs are already predictions (so they can be checked on hand-made
cases), jitted JAX where a model or the env has to run:

* `sequence_metrics`: greedy texts vs targets (exact match, token accuracy);
* `validity_metrics`: predicted vs true validity, with "invalid" the positive class;
* `replay_to`: the env states of trajectories after a prefix of their recorded actions
  (the Φ0 starts of the employee's milestone);
* `employee_env_rollouts`: the employee's episodes in the true env from those starts;
* `ewm_replay`: the same actions replayed through the EWM transition, to measure how often
  the world model's state leaves the true env's.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.agents import policies, rollout
from scope_jax.env import core
from scope_jax.env.types import Action, Task
from scope_jax.memo import cached_by_identity
from scope_jax.models.config import EOS, PAD
from scope_jax.text.parse import parse_action
from scope_jax.world.compiled import World


def _targets(tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """numpy twin of `models.text.decoder_targets`: content, then an EOS where room."""
    tokens = np.asarray(tokens)
    n = (tokens != PAD).sum(-1, keepdims=True)
    has_eos = (tokens == EOS).any(-1, keepdims=True)
    at_end = np.arange(tokens.shape[-1]) == n
    targets = np.where(at_end & ~has_eos, EOS, tokens)
    return targets, targets != PAD


def sequence_metrics(predicted: np.ndarray, tokens: np.ndarray) -> dict[str, float]:
    """Greedy outputs [N, L] vs target texts [N, L'] (content, PAD after; L' <= L): the
    share of texts decoded exactly (content and the EOS after it) and the token accuracy
    over the content + EOS positions."""
    predicted, tokens = np.asarray(predicted), np.asarray(tokens)
    if predicted.shape[0] != tokens.shape[0]:
        raise ValueError(f"{predicted.shape[0]} predictions for {tokens.shape[0]} targets")
    if tokens.shape[0] == 0:
        return {"n": 0, "exact_match": float("nan"), "token_accuracy": float("nan")}
    width = min(predicted.shape[1], tokens.shape[1])
    targets, mask = _targets(tokens[:, :width])
    right = (predicted[:, :width] == targets) | ~mask
    return {
        "n": int(tokens.shape[0]),
        "exact_match": float(right.all(-1).mean()),
        "token_accuracy": float((right & mask).sum() / max(mask.sum(), 1)),
    }


def validity_metrics(predicted_valid, valid) -> dict[str, float]:
    """Accuracy, and precision / recall of "invalid" (the class a world model must not
    miss), with the confusion counts. NaN where a ratio has no denominator."""
    predicted_valid = np.asarray(predicted_valid, bool).reshape(-1)
    valid = np.asarray(valid, bool).reshape(-1)
    if predicted_valid.shape != valid.shape:
        raise ValueError(f"{predicted_valid.size} predictions for {valid.size} labels")
    tp = int((~predicted_valid & ~valid).sum())
    fp = int((~predicted_valid & valid).sum())
    fn = int((predicted_valid & ~valid).sum())
    n = valid.size
    ratio = lambda a, b: a / b if b else float("nan")  # noqa: E731
    return {
        "n": n,
        "accuracy": ratio(int((predicted_valid == valid).sum()), n),
        "invalid_share": ratio(int((~valid).sum()), n),
        "invalid_precision": ratio(tp, tp + fp),
        "invalid_recall": ratio(tp, tp + fn),
        "true_invalid": tp,
        "false_invalid": fp,
        "missed_invalid": fn,
    }


@functools.partial(jax.jit, static_argnames=("steps",))
def replay_to(world: World, task: Task, actions: Action, stop, steps: int):
    """(s_{stop-1}, s_stop) of each trajectory: its first `stop` recorded actions ([B, T]
    leading axes) executed in the true env from `reset`; s_{-1} is the reset state (the
    dataset's empty inventory before the first step)."""

    def one(task, actions, stop):
        def body(carry, xs):
            prev, state = carry
            t, action = xs
            new_state, _ = core.step(world, state, action)
            take = t < stop
            prev = jax.tree.map(lambda a, b: jnp.where(take, a, b), state, prev)
            state = jax.tree.map(lambda a, b: jnp.where(take, a, b), new_state, state)
            return (prev, state), None

        start = core.reset(world, task)
        xs = (jnp.arange(steps), jax.tree.map(lambda x: x[:steps], actions))
        (prev, state), _ = jax.lax.scan(body, (start, start), xs)
        return prev, state

    return jax.vmap(one)(task, actions, stop)


def employee_env_rollouts(
    models,
    params,
    tables,
    world: World,
    prev,
    state,
    seen,
    true,
    key,
    greedy: bool,
    max_steps: int = 8,
    retry: bool = True,
    sampled_retry: bool = False,
):
    """The employee's episodes ([B] batch) in the true env (non-strict, as the reference).
    The parameters are an argument of the jitted program, so calls with other parameters
    of the same shapes (before / after a training stage) compile once."""
    run = _env_rollouts(models, tables, world, greedy, max_steps, retry, sampled_retry)
    return run(params, jax.random.split(key, seen.shape[0]), prev, state, seen, true)


@cached_by_identity
def _env_rollouts(models, tables, world, greedy, max_steps, retry, sampled_retry):
    transition = rollout.env_transition(world)

    def batch(params, keys, prev, state, seen, true):
        employee = policies.employee_fn(models, params, tables, greedy=greedy)

        def one(key, prev, state, seen, true):
            return rollout.employee_rollout(
                key,
                employee,
                transition,
                state,
                prev,
                seen,
                true,
                max_steps,
                retry,
                sampled_retry=sampled_retry,
            )

        return jax.vmap(one)(keys, prev, state, seen, true)

    return jax.jit(batch)


def ewm_replay(
    models, params, tables, world: World, prev, state, trace, threshold: float = 0.0
) -> dict[str, np.ndarray]:
    """Replay each episode's executed action tokens through the EWM transition (accepting
    above `threshold`) from the same start; per episode: `diverged` (the EWM's held counts
    differ from the true env's before some executed step or at the end) and the EWM's
    validity decision per step."""
    transition = policies.ewm_transition(models, params, world, tables, threshold)

    def one(prev, state, tokens, active, true_counts, true_final):
        def body(carry, xs):
            prev, state, diverged = carry
            tokens, active, counts = xs
            diverged = diverged | (active & jnp.any(rollout.held(state) != counts))
            action = parse_action(tables, tokens)
            new_state, valid = transition(jax.random.key(0), prev, state, action, tokens)
            keep = lambda n, o: jnp.where(active, n, o)  # noqa: E731
            prev = jax.tree.map(keep, state, prev)
            state = jax.tree.map(keep, new_state, state)
            return (prev, state, diverged), valid

        (_, final, diverged), valid = jax.lax.scan(
            body, (prev, state, jnp.bool_(False)), (tokens, active, true_counts)
        )
        diverged = diverged | jnp.any(rollout.held(final) != true_final)
        return diverged, valid

    run = jax.jit(jax.vmap(one))
    diverged, valid = run(
        prev, state, trace.tokens, trace.active, trace.view.counts, rollout.held(trace.final_state)
    )
    return {"diverged": np.asarray(diverged), "ewm_valid": np.asarray(valid)}


def strict_validity(world: World, task: Task, counts, tokens, tables) -> np.ndarray:
    """Validity of action tokens [B, L] in states `counts` [B, I] under the strict
    symbolic step (a craft must also be one of the task's commands: the EWM's label)."""

    def one(task, counts, tokens):
        state = core.state_from_counts(world, task, counts)
        _, result = core.step(world, state, parse_action(tables, tokens), strict_commands=True)
        return result.valid

    return np.asarray(jax.jit(jax.vmap(one))(task, counts, tokens))
