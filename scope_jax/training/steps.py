"""One jitted optax step per model, plus its evaluation step.

`make_training(config)` returns a `ModelTraining`: the optimiser, `init(key) -> TrainState`,
`train_step(state, batch, key) -> (state, metrics)` and `eval_step(params, batch) -> sums`.
Both steps are pure and jitted. Batches are dicts of arrays with a leading batch axis:

  autoencoder: tokens [B, L]
  ewm:         commands [B, M, d], command_mask [B, M], state_prev, state, action [B, d],
               valid [B] bool
  policy:      commands, command_mask, goal, state_prev, state, tokens [B, L],
               weight [B] (optional: per-example weights of the CEM's weighted NLL),
               target_latent [B, d] (optional: the latent-matching term's target)

`eval_step` returns {metric: (numerator, denominator)} so that `loops.evaluate` can sum over
batches and divide once (a mean of per-batch ratios would weight batches wrongly).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import traverse_util

from scope_jax.models.autoencoder import Autoencoder, exact_match
from scope_jax.models.config import AutoencoderConfig, EWMConfig, PolicyConfig
from scope_jax.models.ewm import EWM, EWMInputs, validity_counts
from scope_jax.models.policy import Policy, PolicyInputs, is_shared_text_io
from scope_jax.models.text import decoder_targets
from scope_jax.training.train_state import TrainState, apply_gradients, create_train_state

# Built once per (config, ...): configs are frozen and hashable, and reusing the jitted
# functions means a second run with the same config compiles nothing.
_cached = functools.lru_cache(maxsize=64)


class ModelTraining(NamedTuple):
    name: str
    config: Any
    model: Any  # Autoencoder | EWM | Policy
    optimizer: optax.GradientTransformation
    train_step: Callable  # (state, batch, key) -> (state, metrics)
    eval_step: Callable  # (params, batch) -> {name: (numerator, denominator)}
    init: Callable  # key -> TrainState (fresh params and optimiser state)
    state_from_params: Callable  # params -> TrainState (e.g. a policy initialised from the AE)


def _training(name, config, model, optimizer, loss_fn, eval_step) -> ModelTraining:
    """Jit everything once: an eager optimiser init would compile one tiny program per
    parameter shape. `init` reuses the model's own jitted init (shared with other users of
    the same config) rather than compiling a second copy of it."""
    state_from_params = jax.jit(lambda params: create_train_state(params, optimizer))

    return ModelTraining(
        name=name,
        config=config,
        model=model,
        optimizer=optimizer,
        train_step=_jitted_step(loss_fn, optimizer),
        eval_step=jax.jit(eval_step),
        init=lambda key: state_from_params(model.init(key)),
        state_from_params=state_from_params,
    )


def _jitted_step(loss_fn, optimizer):
    """(state, batch, key) -> (state, metrics) for loss_fn(params, batch, key) -> (loss, m)."""

    def train_step(state: TrainState, batch, key: jax.Array):
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, batch, key)
        metrics = dict(metrics, grad_norm=optax.tree.norm(grads))
        return apply_gradients(state, grads, optimizer), metrics

    return jax.jit(train_step)


def _fraction(numerator, denominator):
    return (jnp.sum(numerator).astype(jnp.float32), jnp.sum(denominator).astype(jnp.float32))


@_cached
def autoencoder_training(config: AutoencoderConfig) -> ModelTraining:
    model = Autoencoder(config)
    optimizer = optax.adam(config.learning_rate)

    def loss_fn(params, batch, key):
        del key  # the autoencoder has no dropout
        return model.loss(params, batch["tokens"])

    def eval_step(params, batch):
        tokens = batch["tokens"]
        targets, mask = decoder_targets(tokens)
        logits = model.logits(params, tokens)
        logp = jax.nn.log_softmax(logits, -1)
        nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
        n = jnp.ones(tokens.shape[0])
        return {
            "loss": _fraction(jnp.where(mask, nll, 0.0), mask),
            "token_accuracy": _fraction((jnp.argmax(logits, -1) == targets) & mask, mask),
            # The real test of a latent: greedy decoding from it alone gives the text back.
            "exact_match": _fraction(exact_match(model.reconstruct(params, tokens), tokens), n),
        }

    return _training("autoencoder", config, model, optimizer, loss_fn, eval_step)


def ewm_optimizer(config: EWMConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """Adam with PyTorch-style weight decay (L2 added to the gradient before Adam, as
    `torch.optim.Adam(weight_decay=...)`) and the lr halved every `lr_halve_every_epochs`."""
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be >= 1, got {steps_per_epoch}")
    schedule = optax.exponential_decay(
        init_value=config.learning_rate,
        transition_steps=config.lr_halve_every_epochs * steps_per_epoch,
        decay_rate=0.5,
        staircase=True,
    )
    return optax.chain(
        optax.add_decayed_weights(config.weight_decay),
        optax.scale_by_adam(),
        optax.scale_by_learning_rate(schedule),
    )


@_cached
def ewm_training(config: EWMConfig, steps_per_epoch: int) -> ModelTraining:
    model = EWM(config)
    optimizer = ewm_optimizer(config, steps_per_epoch)

    def loss_fn(params, batch, key):
        return model.loss(params, EWMInputs.from_batch(batch), batch["valid"], key)

    def eval_step(params, batch):
        valid = batch["valid"].astype(bool)
        logits = model.logit(params, EWMInputs.from_batch(batch))
        bce = optax.sigmoid_binary_cross_entropy(logits, valid.astype(jnp.float32))
        c = validity_counts(logits, valid)
        n = jnp.ones(valid.shape[0])
        tp, fp, fn = c["true_invalid"], c["false_invalid"], c["missed_invalid"]
        return {
            "loss": _fraction(bce, n),
            "accuracy": _fraction((logits >= 0) == valid, n),
            "invalid_precision": _fraction(tp, tp + fp),
            "invalid_recall": _fraction(tp, tp + fn),
        }

    return _training("ewm", config, model, optimizer, loss_fn, eval_step)


def policy_optimizer(config: PolicyConfig) -> optax.GradientTransformation:
    """Adam; with `share_text_io` the decoder's embedding and output projection (the
    autoencoder's) get zero updates and no Adam state."""
    adam = optax.adam(config.learning_rate)
    if not config.share_text_io:
        return adam

    def labels(params):
        flat = traverse_util.flatten_dict(params)
        marks = {p: "frozen" if is_shared_text_io(p) else "train" for p in flat}
        return traverse_util.unflatten_dict(marks)

    return optax.multi_transform({"train": adam, "frozen": optax.set_to_zero()}, labels)


def policy_loss(model: Policy, params, batch, key):
    """(loss, metrics) of the policy objective on a batch: the weighted NLL plus the
    config's KL and latent-match terms (`Policy.weighted_loss`). Imitation trains on it
    with no weights (all ones); the CEM's `imitation_loss` option on its drawn rows."""
    tokens = batch["tokens"]
    weight = batch.get("weight", jnp.ones(tokens.shape[0]))
    inputs = PolicyInputs.from_batch(batch)
    return model.weighted_loss(params, key, inputs, tokens, weight, batch.get("target_latent"))


@_cached
def policy_training(config: PolicyConfig) -> ModelTraining:
    """Imitation and the CEM share this step: imitation passes no weights (all ones)."""
    model = Policy(config)
    optimizer = policy_optimizer(config)

    def loss_fn(params, batch, key):
        return policy_loss(model, params, batch, key)

    def eval_step(params, batch):
        inputs, tokens = PolicyInputs.from_batch(batch), batch["tokens"]
        out = model.forward(params, None, inputs, tokens)  # z = mu: the evaluation policy
        n = jnp.ones(tokens.shape[0])
        return {
            "nll": _fraction(-out["log_prob"], n),
            "token_accuracy": _fraction(out["token_correct"], out["token_count"]),
            "exact_match": _fraction(exact_match(model.greedy(params, inputs), tokens), n),
        }

    return _training("policy", config, model, optimizer, loss_fn, eval_step)


def make_training(config, steps_per_epoch: int | None = None) -> ModelTraining:
    """The `ModelTraining` for any model config (the EWM's lr schedule needs the epoch size)."""
    if isinstance(config, AutoencoderConfig):
        return autoencoder_training(config)
    if isinstance(config, EWMConfig):
        if steps_per_epoch is None:
            raise ValueError("the EWM's lr schedule needs steps_per_epoch")
        return ewm_training(config, steps_per_epoch)
    if isinstance(config, PolicyConfig):
        return policy_training(config)
    raise TypeError(f"no training for config type {type(config).__name__}")


def make_train_step(config, steps_per_epoch: int | None = None) -> Callable:
    """The jitted (state, batch, key) -> (state, metrics) of a model config."""
    return make_training(config, steps_per_epoch).train_step
