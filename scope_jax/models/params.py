"""Parameter counts per component (the paper reports 11.04M in total).

Counts come from the real modules' init under `jax.eval_shape`, so nothing is allocated and
the numbers cannot drift from the code. A policy's decoder embedding and output projection
are the autoencoder's when `share_text_io` is set; they are then counted once, in the
autoencoder, and listed as `shared` for the policy.
"""

from __future__ import annotations

import math

import jax
from flax import traverse_util

from scope_jax.models.autoencoder import Autoencoder
from scope_jax.models.config import ModelsConfig, PolicyConfig, preset
from scope_jax.models.ewm import EWM
from scope_jax.models.policy import Policy, is_shared_text_io

PAPER_TOTAL = 11.04e6


def _shapes(init):
    return traverse_util.flatten_dict(jax.eval_shape(init, jax.random.key(0)))


def _size(shapes) -> int:
    return sum(math.prod(s.shape) for s in shapes.values())


def _by_top(shapes) -> dict[str, int]:
    out: dict[str, int] = {}
    for path, s in shapes.items():
        name = "/".join(path[:2]) if path[0] == "decoder" else path[0]
        out[name] = out.get(name, 0) + math.prod(s.shape)
    return out


def _policy_counts(config: PolicyConfig) -> dict:
    shapes = _shapes(Policy(config).init)
    shared = {p: s for p, s in shapes.items() if config.share_text_io and is_shared_text_io(p)}
    own = {p: s for p, s in shapes.items() if p not in shared}
    return {"params": _size(own), "shared": _size(shared), "parts": _by_top(own)}


def count_params(preset_name: str | ModelsConfig, vocab_size: int | None = None) -> dict:
    """{component: {"params", "parts", ["shared"]}, "total": n, "paper_total", "ratio"}.

    `preset_name` may be a preset name (then `vocab_size` is required) or a ModelsConfig.
    """
    if isinstance(preset_name, ModelsConfig):
        config = preset_name
    else:
        if vocab_size is None:
            raise ValueError("count_params needs vocab_size with a preset name")
        config = preset(preset_name, vocab_size)
    ae_shapes = _shapes(Autoencoder(config.autoencoder).init)
    ewm_shapes = _shapes(EWM(config.ewm).init)
    result = {
        "preset": config.preset,
        "vocab_size": config.vocab_size,
        "autoencoder": {"params": _size(ae_shapes), "parts": _by_top(ae_shapes)},
        "ewm": {"params": _size(ewm_shapes), "parts": _by_top(ewm_shapes)},
        "employee": _policy_counts(config.employee),
        "manager": _policy_counts(config.manager),
    }
    total = sum(result[k]["params"] for k in ("autoencoder", "ewm", "employee", "manager"))
    result["total"] = total
    result["paper_total"] = int(PAPER_TOTAL)
    result["ratio_to_paper"] = total / PAPER_TOTAL
    return result


def format_param_counts(counts: dict) -> str:
    """A small table for the CLI (`scope-jax params`)."""
    lines = [f"preset {counts['preset']}, vocab_size {counts['vocab_size']}"]
    for name in ("autoencoder", "ewm", "employee", "manager"):
        entry = counts[name]
        extra = (
            f"  (+{entry['shared']:,} shared with the autoencoder)" if entry.get("shared") else ""
        )
        lines.append(f"  {name:<12}{entry['params']:>12,}{extra}")
        for part, n in entry["parts"].items():
            lines.append(f"      {part:<22}{n:>12,}")
    lines.append(f"  {'total':<12}{counts['total']:>12,}")
    lines.append(
        f"  paper reports {counts['paper_total']:,}: ours is {counts['ratio_to_paper']:.3f}x"
    )
    return "\n".join(lines)
