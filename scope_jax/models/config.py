"""Model and optimiser hyper-parameters as frozen dataclasses (paper App. B).

A preset is data: `preset("paper", vocab_size)` returns a `ModelsConfig` holding one config
per model. `paper` is Appendix B verbatim; `cpu` and `quick` keep every architectural
choice and every optimiser setting and only shrink widths, so the same stages run on a
2-core CPU. Fields the paper does not state (e.g. how many commands a task may list, the
KL weight of the variational policy) are named here and documented where they are used.

Token conventions shared with the tokenizer: int32 arrays [..., L], PAD 0, BOS 1, EOS 2,
UNK 3; content first, PAD after it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

PAD, BOS, EOS, UNK = 0, 1, 2, 3

# The ADaPT test games list up to 72 commands; 80 leaves room for generated tasks.
DEFAULT_MAX_COMMANDS = 80


@dataclass(frozen=True)
class AutoencoderConfig:
    """LSTM autoencoder: token embedding -> LSTM -> latent -> LSTM decoder -> logits."""

    vocab_size: int
    embed_dim: int = 256
    hidden_dim: int = 512
    latent_dim: int = 64
    max_len: int = 30  # token width of the texts; content must leave room for EOS
    learning_rate: float = 1e-3
    batch_size: int = 128
    # The encoder reads the text back to front (Sutskever et al., 2014), so the first
    # tokens the decoder must emit are the last the encoder saw. The paper does not say.
    reverse_input: bool = False
    # The decoder reads the latent beside every token, not only in its initial state (not
    # in the paper; the CPU presets. Measured at the quick preset, 3000 steps: held-out
    # exact match 0.81 against 0.67, actions 0.95 against 0.79).
    latent_every_step: bool = False


@dataclass(frozen=True)
class EWMConfig:
    """Employee world model: validity classifier, a pre-LN Transformer over latents."""

    latent_dim: int = 64
    d_model: int = 256
    n_layers: int = 2
    n_heads: int = 8
    ff_dim: int = 1024
    dropout: float = 0.1
    max_commands: int = DEFAULT_MAX_COMMANDS
    learning_rate: float = 3e-4
    weight_decay: float = 1e-5  # PyTorch-Adam style: L2 added to the gradient
    lr_halve_every_epochs: int = 50
    batch_size: int = 64
    # Class imbalance: an invalid example's weight in the BCE (a valid one's is 1), e.g.
    # n_valid / n_invalid of the training set; 1 is the unweighted loss.
    invalid_weight: float = 1.0


@dataclass(frozen=True)
class PolicyConfig:
    """Variational seq2seq policy (employee and manager share it).

    The text decoder mirrors the autoencoder's (same embed/hidden/latent widths) so that it
    can be initialised from it. With `share_text_io` the decoder's token embedding and output
    projection are the autoencoder's, frozen (not trained, counted once); only the decoder's
    LSTM and its state initialiser are fine-tuned.
    """

    vocab_size: int
    latent_dim: int = 64  # width of the input latents and of z
    hidden_dim: int = 512  # the unidirectional LSTM over the input latents
    dropout: float = 0.1
    max_commands: int = DEFAULT_MAX_COMMANDS
    embed_dim: int = 256  # decoder, as the autoencoder's
    decoder_hidden_dim: int = 512  # decoder, as the autoencoder's
    max_len: int = 30
    share_text_io: bool = True
    latent_every_step: bool = False  # as the autoencoder's decoder (it is copied from it)
    # Not in the paper (the CPU presets): each LSTM step also reads the (sub)goal and both
    # states (models/policy.py).
    context_every_step: bool = False
    # Not in the paper (its loss is the NLL alone): a weight on KL(q(z|x) || N(0, I)).
    kl_weight: float = 0.0
    # Not in the paper: a weight on ||mu - y||^2, y the autoencoder's latent of the target
    # text, during imitation (see models/policy.py). 0 reproduces the paper's loss.
    latent_match_weight: float = 0.0
    temperature: float = 1.0  # token sampling temperature of `sample`
    learning_rate: float = 1e-4
    batch_size: int = 256


@dataclass(frozen=True)
class ModelsConfig:
    preset: str
    vocab_size: int
    autoencoder: AutoencoderConfig
    ewm: EWMConfig
    employee: PolicyConfig
    manager: PolicyConfig


@dataclass(frozen=True)
class _Widths:
    embed: int
    hidden: int
    latent: int
    d_model: int
    heads: int
    ff: int
    policy_hidden: int
    # Optimiser settings for the small budgets of a CPU (the paper's where equal).
    ae_batch: int = 128
    ae_lr: float = 1e-3
    imitation_lr: float = 1e-4
    imitation_batch: int = 256
    latent_match: float = 0.0
    # The CPU presets' architectural additions (models/text.py, models/policy.py).
    latent_every_step: bool = False
    context_every_step: bool = False


_WIDTHS = {
    # Appendix B.
    "paper": _Widths(embed=256, hidden=512, latent=64, d_model=256, heads=8, ff=1024,
                     policy_hidden=512),
    # Half widths: about a quarter of the paper's compute per token. Batch 32 and lr 3e-3
    # for the autoencoder (measured: 3x the held-out progress per second of batch 128 on 2
    # cores; at 3000 quick-preset steps lr 3e-3 reaches 0.67 exact match, 1e-3 0.47),
    # imitation at lr 1e-3 and batch 32 with the latent-matching term (models/policy.py;
    # measured at the quick preset, 32K examples: held-out exact match 0.51 at batch 32,
    # 0.23 at 256).
    "cpu": _Widths(embed=128, hidden=256, latent=64, d_model=128, heads=4, ff=512,
                   policy_hidden=256, ae_batch=32, ae_lr=3e-3, imitation_lr=1e-3,
                   latent_match=1.0, imitation_batch=32, latent_every_step=True,
                   context_every_step=True),
    # Half the cpu widths. No run preset uses them since commit 3474c6e (the `quick` preset
    # runs the cpu widths: at these its agent was below the random one); the tests' small
    # models still read them.
    "quick": _Widths(embed=64, hidden=128, latent=32, d_model=64, heads=4, ff=256,
                     policy_hidden=128, ae_batch=32, ae_lr=3e-3, imitation_lr=1e-3,
                     latent_match=1.0, imitation_batch=32, latent_every_step=True,
                     context_every_step=True),
    # Toy widths for the test suite's end-to-end run (the `smoke` run preset).
    "smoke": _Widths(embed=16, hidden=32, latent=16, d_model=16, heads=2, ff=32,
                    policy_hidden=32, ae_batch=32, ae_lr=3e-3, imitation_lr=1e-3,
                    latent_match=1.0, imitation_batch=32, latent_every_step=True,
                    context_every_step=True),
}  # fmt: skip

PRESETS = tuple(_WIDTHS)


def preset(name: str, vocab_size: int) -> ModelsConfig:
    """The configs of every model for a named preset and a vocabulary size."""
    if name not in _WIDTHS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    if vocab_size <= UNK:
        raise ValueError(f"vocab_size must exceed the 4 special tokens, got {vocab_size}")
    w = _WIDTHS[name]
    autoencoder = AutoencoderConfig(
        vocab_size=vocab_size,
        embed_dim=w.embed,
        hidden_dim=w.hidden,
        latent_dim=w.latent,
        batch_size=w.ae_batch,
        learning_rate=w.ae_lr,
        latent_every_step=w.latent_every_step,
    )
    ewm = EWMConfig(latent_dim=w.latent, d_model=w.d_model, n_heads=w.heads, ff_dim=w.ff)
    employee = PolicyConfig(
        vocab_size=vocab_size,
        latent_dim=w.latent,
        hidden_dim=w.policy_hidden,
        embed_dim=w.embed,
        decoder_hidden_dim=w.hidden,
        batch_size=w.imitation_batch,
        learning_rate=w.imitation_lr,
        latent_match_weight=w.latent_match,
        latent_every_step=w.latent_every_step,
        context_every_step=w.context_every_step,
    )
    manager = dataclasses.replace(employee, batch_size=16)
    return ModelsConfig(name, vocab_size, autoencoder, ewm, employee, manager)


_CONFIG_TYPES = {
    cls.__name__: cls for cls in (AutoencoderConfig, EWMConfig, PolicyConfig, ModelsConfig)
}


def config_to_dict(config: Any) -> dict[str, Any]:
    """JSON-ready dict of a config, tagged with its type so a loader can tell models apart."""
    if not dataclasses.is_dataclass(config) or type(config).__name__ not in _CONFIG_TYPES:
        raise TypeError(f"not a model config: {type(config).__name__}")
    return {"type": type(config).__name__, **dataclasses.asdict(config)}


def config_from_dict(data: dict[str, Any]) -> Any:
    """Inverse of `config_to_dict`."""
    data = dict(data)
    kind = data.pop("type", None)
    if kind not in _CONFIG_TYPES:
        raise ValueError(f"unknown config type {kind!r}")
    if kind == "ModelsConfig":
        for field in ("autoencoder", "ewm", "employee", "manager"):
            sub_type = {"autoencoder": "AutoencoderConfig", "ewm": "EWMConfig"}.get(
                field, "PolicyConfig"
            )
            data[field] = config_from_dict({"type": sub_type, **data[field]})
    return _CONFIG_TYPES[kind](**data)


def config_differences(expected: dict[str, Any], found: dict[str, Any], prefix="") -> list[str]:
    """Human-readable list of the fields where two config dicts differ (dotted names)."""
    out = []
    for key in sorted(set(expected) | set(found)):
        name = f"{prefix}{key}"
        if key not in found:
            out.append(f"{name}: missing in the checkpoint (expected {expected[key]!r})")
        elif key not in expected:
            out.append(f"{name}: unexpected field in the checkpoint ({found[key]!r})")
        elif isinstance(expected[key], dict) and isinstance(found[key], dict):
            out.extend(config_differences(expected[key], found[key], prefix=f"{name}."))
        elif expected[key] != found[key]:
            out.append(f"{name}: checkpoint has {found[key]!r}, expected {expected[key]!r}")
    return out
