"""Stage `latents`: the frozen autoencoder's latent of every distinct text the later stages
read, so that they train on gathered latents and never run the encoder (`batches`).

For the train and held-out splits: every Φ row's states, action and subgoal (at the
run's decomposition), one sampled random action per recorded step (the EWM's balance set,
labelled by the strict symbolic step), every command and goal.  Writes
`<out>/latents/latents.npz`: `texts`, `latents`, `command_latents`, and per split the id
arrays of Φ.  Outputs: that cache as a dict of arrays.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax import keys
from scope_jax.agents import policies
from scope_jax.agents.exploration import random_action_tokens
from scope_jax.data import corpus
from scope_jax.env import core
from scope_jax.env.types import Task
from scope_jax.pipeline.batches import batched, batched_tree, fit_to, length_stats
from scope_jax.pipeline.budget import HELDOUT
from scope_jax.pipeline.graph import Stage, StageOutput
from scope_jax.text.parse import parse_action
from scope_jax.text.render import render_counts, render_goal
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.world.compiled import default_world

NAME = "latents"
LATENTS = "latents.npz"
SPLITS = ("train", HELDOUT)
SPLIT_IDS = {"train": 0, "valid": 1, "test": 2}


def _render_rows(world, tables, length: int, action_length: int):
    """Jitted over Φ rows: state tokens at `length`, one random action per row (a task
    command as written, or a get of an item named by one; drawn from the row's key) with
    its tokens, and the strict symbolic validity of the recorded and the random action."""

    def one(split_key, trajectory, t, prev_counts, counts, action_tokens, commands, goal):
        key = jax.random.fold_in(jax.random.fold_in(split_key, trajectory), t)
        n_commands = jnp.sum(commands >= 0)
        task = Task(goal=goal, commands=commands, n_commands=n_commands)
        random_tokens = random_action_tokens(world, tables, key, commands, action_length)

        state = core.state_from_counts(world, task, counts)

        def strict(tokens):
            _, result = core.step(world, state, parse_action(tables, tokens), True)
            return result.valid

        return (
            render_counts(tables, prev_counts, length),
            render_counts(tables, counts, length),
            random_tokens,
            strict(action_tokens),
            strict(random_tokens),
        )

    return jax.jit(jax.vmap(one, in_axes=(None,) + (0,) * 7))


class _TextTable:
    """Distinct token rows -> ids, collected over many arrays (deduplicated at the end)."""

    def __init__(self, length: int):
        self.length, self.parts, self.sizes = length, [], []

    def add(self, tokens) -> int:
        """Register rows; returns a handle resolved by `ids` after `finish`."""
        self.parts.append(fit_to(np.asarray(tokens), self.length).astype(np.int16))
        return len(self.parts) - 1

    def finish(self):
        every = np.concatenate(self.parts)
        self.texts, inverse = np.unique(every, axis=0, return_inverse=True)
        bounds = np.cumsum([0] + [p.shape[0] for p in self.parts])
        self._inverse = [
            inverse.reshape(-1)[a:b].astype(np.int32)
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]

    def ids(self, handle: int) -> np.ndarray:
        return self._inverse[handle]


def run(ctx, inputs, budget) -> StageOutput:
    autoencoder_params = inputs["autoencoder"]
    config = ctx.config
    began = time.perf_counter()
    tokenizer, world = default_tokenizer(), default_world()
    tables = tokenizer.tables
    length = config.autoencoder.max_len
    action_length = config.employee.max_len
    render = _render_rows(world, tables, length, action_length)
    table = _TextTable(length)
    arrays: dict[str, np.ndarray] = {}
    handles: dict[str, int] = {}
    stats: dict[str, dict] = {}
    key = ctx.key_for(NAME, keys.RANDOM_ACTIONS)
    for split in SPLITS:
        parts: dict[str, list] = {}
        for rows in corpus.iter_batches(
            corpus.phi,
            ctx.dataset[split],
            budget.decomposition,
            trajectories=1024,
            state_form="counts",
        ):
            n = rows["goal"].shape[0]
            # A row's random action depends only on (seed, split, trajectory, t).
            split_key = jax.random.fold_in(key, SPLIT_IDS[split])
            out_rows = batched_tree(
                lambda *a, k=split_key: render(k, *a),
                (
                    rows["trajectory"],
                    rows["t"],
                    rows["state_prev"],
                    rows["state"],
                    rows["action"],
                    rows["commands"].astype(np.int32),
                    rows["goal"],
                ),
                n,
                2048,
            )
            prev_tok, state_tok, random_tok, recorded_strict, random_strict = out_rows
            for name, value in (
                ("state_prev", prev_tok),
                ("state", state_tok),
                ("action", rows["action"]),
                ("random_action", random_tok),
                ("subgoal", rows["subgoal"]),
                ("commands", rows["commands"]),
                ("recorded_valid", rows["valid"]),
                ("valid", recorded_strict),
                ("random_valid", random_strict),
                ("injected", rows["injected"]),
                ("trajectory", rows["trajectory"]),
                ("t", rows["t"]),
                ("goal", rows["goal"]),
            ):
                parts.setdefault(name, []).append(np.asarray(value))
        merged = {k: np.concatenate(v) for k, v in parts.items()}
        order = np.lexsort((merged["t"], merged["trajectory"]))
        merged = {k: v[order] for k, v in merged.items()}
        for name in ("state_prev", "state", "action", "random_action", "subgoal"):
            handles[f"{split}__{name}"] = table.add(merged.pop(name))
        for name, value in merged.items():
            arrays[f"{split}__{name}"] = value
        stats[split] = {
            "rows": int(order.size),
            "recorded_invalid_share": float(1 - arrays[f"{split}__valid"].mean()),
            "random_invalid_share": float(1 - arrays[f"{split}__random_valid"].mean()),
            "strict_label_differs_from_recorded": int(
                (arrays[f"{split}__valid"] != arrays[f"{split}__recorded_valid"]).sum()
            ),
        }
    goal_tokens = jax.vmap(lambda g: render_goal(tables, g, length))(jnp.asarray(world.goals))
    handles["goals"] = table.add(np.asarray(goal_tokens))
    table.finish()
    for name, handle in handles.items():
        arrays[f"{name}_id" if "__" in name else "goal_ids"] = table.ids(handle)
    render_s = time.perf_counter() - began
    t0 = time.perf_counter()
    models = policies.Models.from_config(config)
    encode = lambda x: models.autoencoder.encode(autoencoder_params, x)  # noqa: E731
    arrays["texts"] = table.texts
    arrays["latents"] = batched(encode, table.texts.astype(np.int32), 2048).astype(np.float32)
    arrays["command_latents"] = np.asarray(
        policies.command_latents(models, autoencoder_params, tables), np.float32
    )
    encode_s = time.perf_counter() - t0
    folder = ctx.folder(NAME)
    np.savez(os.path.join(folder, LATENTS + ".partial.npz"), **arrays)
    os.replace(os.path.join(folder, LATENTS + ".partial.npz"), os.path.join(folder, LATENTS))
    metrics = {
        "distinct_texts": int(table.texts.shape[0]),
        "text_lengths": length_stats(table.texts, length),
        "splits": stats,
        "seconds": {"render": render_s, "encode": encode_s},
        "encode_texts_per_s": table.texts.shape[0] / max(encode_s, 1e-9),
    }
    return StageOutput(load_latents(ctx.out), metrics)


def load_latents(out: str) -> dict[str, np.ndarray]:
    """The latent cache of the run folder `out`."""
    with np.load(os.path.join(out, NAME, LATENTS)) as f:
        return {k: f[k] for k in f.files}


def load(ctx, inputs, budget):
    del inputs, budget
    return load_latents(ctx.out)


STAGE = Stage(
    NAME,
    needs=("autoencoder",),
    part="latents",
    reads=("decomposition",),
    run=run,
    load=load,
    model="autoencoder",
    about=__doc__.splitlines()[0],
)
