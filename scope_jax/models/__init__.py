"""SCOPE's models as pure Flax linen modules with functional wrappers."""

from scope_jax.models.autoencoder import Autoencoder, AutoencoderModule
from scope_jax.models.config import (
    PRESETS,
    AutoencoderConfig,
    EWMConfig,
    ModelsConfig,
    PolicyConfig,
    preset,
)
from scope_jax.models.ewm import EWM, EWMInputs, EWMModule
from scope_jax.models.params import count_params, format_param_counts
from scope_jax.models.policy import (
    Policy,
    PolicyInputs,
    PolicyModule,
    init_decoder_from_autoencoder,
)

__all__ = [
    "PRESETS",
    "Autoencoder",
    "AutoencoderConfig",
    "AutoencoderModule",
    "EWM",
    "EWMConfig",
    "EWMInputs",
    "EWMModule",
    "ModelsConfig",
    "Policy",
    "PolicyConfig",
    "PolicyInputs",
    "PolicyModule",
    "count_params",
    "format_param_counts",
    "init_decoder_from_autoencoder",
    "preset",
]
