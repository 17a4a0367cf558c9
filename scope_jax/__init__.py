"""SCOPE-JAX: TextCraft and the SCOPE hierarchical planner as pure JAX functions.

Layout: `world` (recipe book -> arrays), `env` (functional reset/step, tasks),
`text` (tokenizer, JAX parse/render, the drop-in `TextCraftEnv`), `planning` (the
expert planner), `data` (demonstrations, subgoal decompositions), `models`, `training`.
"""

__version__ = "0.1.0"

__all__ = ["TextCraftEnv", "__version__"]


def __getattr__(name):
    # Lazy, so `import scope_jax` (and `scope-jax --help`) does not start JAX.
    if name == "TextCraftEnv":
        from scope_jax.text.textenv import TextCraftEnv

        return TextCraftEnv
    raise AttributeError(f"module 'scope_jax' has no attribute {name!r}")
