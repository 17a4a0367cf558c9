"""What every stage builds the same way: the models' config at the pipeline's text width,
the rollout models narrowed to a batch's command width, and parameters restored from a
finished stage's checkpoint.

The autoencoder's `max_len` is a pipeline override (`PIPELINE_MAX_LEN`): the paper's 30
tokens cut the longest inventories (measured on the quick dataset's corpus: max 30 content
tokens, p99 20, 0.03% over 29); 32 holds every text with its EOS, for ~7% more LSTM steps
than 30.  The rollouts render states at this width too.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.agents import policies
from scope_jax.models.config import ModelsConfig, preset
from scope_jax.pipeline.batches import command_width
from scope_jax.training import restore_checkpoint
from scope_jax.training.loops import CHECKPOINT_DIR, init_key

PIPELINE_MAX_LEN = 32


def pipeline_config(name_or_config, vocab_size: int | None = None) -> ModelsConfig:
    """A `ModelsConfig`: a preset by name with the pipeline's `max_len` override, or as given."""
    if isinstance(name_or_config, ModelsConfig):
        return name_or_config
    if vocab_size is None:
        from scope_jax.text.tokenizer import default_tokenizer

        vocab_size = default_tokenizer().vocab_size
    config = preset(name_or_config, vocab_size)
    ae = dataclasses.replace(config.autoencoder, max_len=PIPELINE_MAX_LEN)
    return dataclasses.replace(config, autoencoder=ae)


def rollout_models(config: ModelsConfig, width: int) -> policies.Models:
    """The models as the rollouts run them: the command axis cut to the data's width
    (exact, see `batches`); parameters are unchanged."""
    narrow = lambda c: dataclasses.replace(c, max_commands=width)  # noqa: E731
    return policies.Models.from_config(
        dataclasses.replace(
            config,
            ewm=narrow(config.ewm),
            employee=narrow(config.employee),
            manager=narrow(config.manager),
        )
    )


def rollout_width(config: ModelsConfig, *command_arrays) -> int:
    """The command width bucket that holds every task of `command_arrays`."""
    n = max(int((np.asarray(c) >= 0).sum(-1).max(initial=0)) for c in command_arrays)
    return command_width(n, config.employee.max_commands)


def with_ewm_threshold(cem_config, budget, ewm_outputs):
    """A CEM config whose world model accepts at the EWM stage's calibrated threshold
    (when `budget.ewm.calibrate`; otherwise the config's own)."""
    if not budget.ewm.calibrate:
        return cem_config
    return dataclasses.replace(cem_config, ewm_threshold=float(ewm_outputs["threshold"]))


def restore_params(folder: str, training, vocabulary, seed: int):
    """The parameters of a finished training stage's last checkpoint."""
    target = jax.eval_shape(training.init, init_key(seed))
    state, _ = restore_checkpoint(
        os.path.join(folder, CHECKPOINT_DIR),
        target,
        config=training.config,
        vocabulary=vocabulary,
    )
    return state.params


def load_trained(ctx, stage: str, model_config, steps: int | None = None):
    """The parameters of the finished training stage `stage` of `ctx`'s run folder (its
    model config `model_config`; `steps`: the schedule length it trained with)."""
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.training import make_training

    training = make_training(model_config) if steps is None else make_training(model_config, steps)
    return restore_params(
        ctx.folder(stage), training, default_tokenizer().vocab, ctx.seed_for(stage)
    )


def agent_params(autoencoder, ewm, latents, employee=None, manager=None) -> policies.AgentParams:
    """The agent's parameters from the stages' outputs (the latent cache gives the command
    latents)."""
    return policies.AgentParams(
        autoencoder=autoencoder,
        ewm=ewm,
        employee=employee,
        manager=manager,
        command_latents=jnp.asarray(latents["command_latents"]),
    )
