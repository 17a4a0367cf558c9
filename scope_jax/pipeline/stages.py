"""The training pipeline's first stages (SPEC.md §4 steps 1-3, §6), one function each.

    train_autoencoder -> cache_latents -> train_ewm -> train_employee

Every stage takes the models' config (a `ModelsConfig` or a preset name), the dataset,
the pipeline's output folder, a seed and a `Budget`, and writes into `<out>/<stage>/`:

    checkpoints/    orbax TrainState checkpoints (`training.fit`: exact resume)
    metrics.jsonl   per-epoch training records
    result.json     the stage's identity (config, budget, seed, dataset), its measured
                    metrics and wall time: written last, so its presence means "done"

A second call finds `result.json` with the same identity and skips the stage (loading its
parameters); an interrupted one resumes from its last checkpoint.  A `result.json` with
another identity is refused (`StageMismatchError`) rather than silently reused.

Why the data are cached latents: the autoencoder is frozen after stage 1, so every text's
latent is a constant.  `cache_latents` encodes each distinct text once (states, subgoals,
actions, commands) and stores Φ as integer ids into that table; the EWM and the employee
train on gathered latents (`Gather`), never running the encoder.

An exact shortcut and a documented override:
* the command axis of a training batch is as wide as the batch needs (a few width buckets,
  `COMMAND_WIDTHS`), not `max_commands`: padding commands are masked out exactly (the
  policy's LSTM carry does not move; the EWM's attention gives them zero weight), and no
  parameter's shape depends on the width (measured: 133 EWM examples/s at the cpu preset
  against ~63 at the full 80);
* the autoencoder's `max_len` is a preset override (`PIPELINE_MAX_LEN`): the paper's 30
  tokens cut the longest inventories (measured on the quick dataset's corpus: max 30
  content tokens, p99 20, 0.03% over 29); 32 holds every text with its EOS, for ~7% more
  LSTM steps than 30.  The rollouts render states at this width too.

Held-out figures are measured on the `valid` split (`HELDOUT`); `test` stays unseen for the
final evaluation of the whole agent.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.agents import cem, policies
from scope_jax.agents.exploration import random_action_tokens
from scope_jax.agents.rollout import held
from scope_jax.data import corpus
from scope_jax.data.subgoals import dense_subgoals
from scope_jax.data.types import Dataset, shown_items
from scope_jax.env import core
from scope_jax.env.types import ActionKind, Task
from scope_jax.errors import ConfigError
from scope_jax.models.config import ModelsConfig, config_to_dict, preset
from scope_jax.models.ewm import EWMInputs
from scope_jax.models.policy import init_decoder_from_autoencoder
from scope_jax.pipeline import metrics as M
from scope_jax.text.parse import parse_action
from scope_jax.text.render import render_counts, render_goal
from scope_jax.training import fit, make_training, restore_checkpoint
from scope_jax.training.loops import CHECKPOINT_DIR, evaluate, init_key

STAGES = ("autoencoder", "latents", "ewm", "employee", "employee_cem", "manager",
          "manager_cem", "evaluation")  # fmt: skip
RESULT = "result.json"
LATENTS = "latents.npz"
PIPELINE_MAX_LEN = 32
COMMAND_WIDTHS = (16, 32, 48)  # then max_commands
DECOMPOSITION = "llm"  # SCOPE's subgoals (f_dc), the default of Budget.decomposition
HELDOUT = "valid"  # the split every held-out figure is measured on (test stays unseen)
_STAGE_DOMAIN = {name: k for k, name in enumerate(STAGES)}


class StageMismatchError(ValueError):
    """A finished stage in the output folder was run with another config/budget/seed/data."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """How much each stage trains and evaluates (presets scale these, not the method)."""

    ae_epochs: int = 10
    ewm_examples: int = 36_000  # subset of (recorded + random) train transitions
    ewm_epochs: int = 1
    employee_examples: int = 40_000  # subset of train Φ
    employee_epochs: int = 1
    eval_examples: int = 2_000  # held-out Φ rows / transitions for the metrics
    eval_starts: int = 512  # held-out Φ0 starts for the rollouts in the true env
    rollout_steps: int = 8
    rollout_modes: tuple[str, ...] = ("greedy", "sampled")  # the employee's decoding
    checkpoint_every: int = 200  # steps between mid-epoch checkpoints
    ae_batch_size: int | None = None  # None: the config's
    decomposition: str = DECOMPOSITION  # the subgoals every stage trains on
    # Employee CEM in the EWM (stage 5).
    employee_cem: cem.CEMConfig = cem.employee_cem()
    employee_cem_iterations: int = 100
    cem_starts: int = 8192  # train Φ0 starts the employee CEM samples from
    # Manager imitation (stage 6) and CEM in the MWM (stage 7).
    manager_examples: int = 40_000  # subset of the train split's subgoal proposals
    manager_epochs: int = 1
    manager_cem: cem.CEMConfig = cem.manager_cem()
    manager_cem_iterations: int = 50
    cem_tasks: int = 4096  # train task instances the manager CEM samples from
    cem_checkpoint_every: int = 10  # CEM iterations between checkpoints
    eval_games: int = 256  # held-out games of the before/after figures of stages 5-7
    # The final evaluation (stage 8) on the test split and on the ADaPT file.
    test_games: int = 1000
    adapt_file: str | None = "default"  # "default": the ADaPT 200 shipped with the data
    subgoal_budget: int = 10


BUDGETS = {
    "smoke": Budget(ae_epochs=1, ewm_examples=128, employee_examples=128, eval_examples=32,
                    eval_starts=8, rollout_steps=3, checkpoint_every=4),
    "quick": Budget(ae_epochs=3, ewm_examples=8_000, employee_examples=8_000,
                    eval_examples=1_000, eval_starts=256),
    "cpu": Budget(),
}  # fmt: skip


@dataclasses.dataclass
class StageResult:
    name: str
    metrics: dict
    wall_s: float
    skipped: bool
    params: object = None  # the trained params (latents: the arrays)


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


# ---------------------------------------------------------------------------------------
# Bookkeeping: identities, results, checkpoints
# ---------------------------------------------------------------------------------------


def _dataset_id(dataset: Dataset) -> dict:
    files = dataset.manifest.get("files", {})
    digest = hashlib.sha256(
        json.dumps({k: v.get("sha256") for k, v in files.items()}, sort_keys=True).encode()
    ).hexdigest()[:16]
    return {"seed": dataset.manifest.get("seed"), "sizes": dataset.manifest.get("sizes"),
            "files": digest}  # fmt: skip


# The budget fields each stage's results depend on (checkpoint_every only sets when a
# resumable checkpoint is written, so it is in none): changing the employee's budget does
# not invalidate a finished autoencoder.
_BUDGET_FIELDS = {
    "autoencoder": ("ae_epochs", "ae_batch_size", "eval_examples"),
    "latents": ("decomposition",),
    "ewm": ("ewm_examples", "ewm_epochs", "eval_examples"),
    "employee": ("employee_examples", "employee_epochs", "eval_examples", "eval_starts",
                 "rollout_steps", "rollout_modes"),
    "employee_cem": ("employee_cem", "employee_cem_iterations", "cem_starts", "eval_starts"),
    "manager": ("manager_examples", "manager_epochs", "eval_examples"),
    "manager_cem": ("manager_cem", "manager_cem_iterations", "cem_tasks", "eval_games",
                    "subgoal_budget"),
    "evaluation": ("test_games", "adapt_file", "subgoal_budget", "rollout_steps"),
}  # fmt: skip
# Every later stage reads the earlier ones, so it depends on their budget fields too.
for _i, _stage in enumerate(STAGES[1:], 1):
    _BUDGET_FIELDS[_stage] = tuple(dict.fromkeys(
        sum((_BUDGET_FIELDS[s] for s in STAGES[: _i + 1]), ())
    ))  # fmt: skip
# The EWM reads (commands, two states, action) and their validity, never a subgoal: its
# result does not depend on the decomposition, so variants of one dataset share it
# (`run.link_shared`).
_BUDGET_FIELDS["ewm"] = tuple(f for f in _BUDGET_FIELDS["ewm"] if f != "decomposition")


def _identity(stage, config: ModelsConfig, dataset, seed, budget, model_config) -> dict:
    return {
        "stage": stage,
        "seed": int(seed),
        "preset": config.preset,
        "config": config_to_dict(model_config),
        "autoencoder": config_to_dict(config.autoencoder),
        "budget": {k: _jsonable(getattr(budget, k)) for k in _BUDGET_FIELDS[stage]},
        "dataset": _dataset_id(dataset),
    }


def _jsonable(value):
    if dataclasses.is_dataclass(value):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(value).items()}
    return list(value) if isinstance(value, tuple) else value


def _finished(folder: str, identity: dict) -> dict | None:
    path = os.path.join(folder, RESULT)
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        result = json.load(fp)
    if result.get("identity") != identity:
        differing = sorted(k for k in identity if result.get("identity", {}).get(k) != identity[k])
        raise StageMismatchError(
            f"{path} was written by a {identity['stage']} run with another "
            f"{', '.join(differing)}; use another output folder or delete {folder}"
        )
    return result


def _write_result(folder: str, identity: dict, metrics: dict, wall_s: float) -> dict:
    result = {"identity": identity, "metrics": metrics, "wall_s": wall_s,
              "load_average": list(os.getloadavg())}  # fmt: skip
    tmp = os.path.join(folder, RESULT + ".partial")
    with open(tmp, "w") as fp:
        json.dump(result, fp, indent=2, sort_keys=True, default=_json_default)
        fp.write("\n")
    os.replace(tmp, os.path.join(folder, RESULT))
    return result


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _restore_params(folder: str, training, vocabulary, seed: int):
    target = jax.eval_shape(training.init, init_key(seed))
    state, _ = restore_checkpoint(
        os.path.join(folder, CHECKPOINT_DIR), target, config=training.config,
        vocabulary=vocabulary,
    )  # fmt: skip
    return state.params


def _stage_seed(seed: int, stage: str) -> int:
    """Each stage's own seed (data order, init, dropout), derived from the pipeline seed."""
    return int(seed) * len(STAGES) + _STAGE_DOMAIN[stage]


def _tokenizer():
    from scope_jax.text.tokenizer import default_tokenizer

    return default_tokenizer()


def _world():
    from scope_jax.world.compiled import default_world

    return default_world()


# ---------------------------------------------------------------------------------------
# Cached-latent batches
# ---------------------------------------------------------------------------------------


def command_width(n: int, max_commands: int, widths: Sequence[int] | None = None) -> int:
    """The narrowest bucket of `widths` (default `COMMAND_WIDTHS`, then `max_commands`)
    holding n commands."""
    for width in COMMAND_WIDTHS if widths is None else widths:
        if n <= width <= max_commands:
            return width
    if n > max_commands:
        raise ConfigError(f"a task lists {n} commands, more than max_commands = {max_commands}")
    return max_commands


class Gather:
    """A lazy [N, ...] array: rows `table[ids[index]]` (ids -1: zeros). `fit` and
    `evaluate` index it like an array, so latents are gathered per batch only."""

    def __init__(self, table: np.ndarray, ids: np.ndarray):
        self.table, self.ids = table, ids

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, index):
        ids = self.ids[index]
        return np.where((ids >= 0)[..., None], self.table[np.maximum(ids, 0)], 0.0)


class Commands:
    """Lazy (latents [N, W, d], mask [N, W]) of command-id rows, W bucketed per batch."""

    def __init__(self, table: np.ndarray, ids: np.ndarray, max_commands: int, mask=False):
        self.table, self.ids, self.max_commands, self.mask = table, ids, max_commands, mask

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, index):
        ids = self.ids[index]
        width = command_width(int((ids >= 0).sum(-1).max(initial=0)), self.max_commands)
        ids = ids[..., :width]
        if self.mask:
            return ids >= 0
        return np.where((ids >= 0)[..., None], self.table[np.maximum(ids, 0)], 0.0)


def _command_rows(table, ids, max_commands):
    return {"commands": Commands(table, ids, max_commands),
            "command_mask": Commands(table, ids, max_commands, mask=True)}  # fmt: skip


def _subset(n: int, size: int, seed: int) -> np.ndarray:
    if size >= n:
        return np.arange(n)
    key = jax.random.key(seed)
    return np.sort(np.asarray(jax.random.permutation(key, n))[:size])


def _select(data: dict, index: np.ndarray) -> dict:
    out = {}
    for k, v in data.items():
        if isinstance(v, Gather):
            out[k] = Gather(v.table, v.ids[index])
        elif isinstance(v, Commands):
            out[k] = Commands(v.table, v.ids[index], v.max_commands, v.mask)
        else:
            out[k] = np.asarray(v)[index]
    return out


# ---------------------------------------------------------------------------------------
# Stage 1: the autoencoder
# ---------------------------------------------------------------------------------------


def _fit_to(tokens: np.ndarray, length: int) -> np.ndarray:
    out = np.zeros((tokens.shape[0], length), np.int32)
    width = min(length, tokens.shape[1])
    out[:, :width] = tokens[:, :width]
    return out


def length_stats(tokens: np.ndarray, max_len: int) -> dict:
    """Content lengths of a corpus and how many texts `max_len` cuts (content + EOS)."""
    lengths = (np.asarray(tokens) != 0).sum(1)
    return {
        "max": int(lengths.max(initial=0)),
        "p50": float(np.percentile(lengths, 50)) if lengths.size else 0.0,
        "p99": float(np.percentile(lengths, 99)) if lengths.size else 0.0,
        "p999": float(np.percentile(lengths, 99.9)) if lengths.size else 0.0,
        "max_len": max_len,
        "cut_share": float((lengths > max_len - 1).mean()) if lengths.size else 0.0,
    }


def train_autoencoder(config, dataset: Dataset, out: str, seed: int, budget: Budget = Budget(),
                      progress: bool = True) -> StageResult:  # fmt: skip
    """Stage 1: the LSTM autoencoder on the train split's text corpus (`text_corpus`:
    inventories, subgoals, goals, actions, every command), 5% of the distinct texts held
    out; metrics: greedy exact match and token accuracy on the held-out texts, per kind."""
    config = pipeline_config(config)
    ae_config = config.autoencoder
    if budget.ae_batch_size:
        ae_config = dataclasses.replace(ae_config, batch_size=budget.ae_batch_size)
    folder = os.path.join(out, "autoencoder")
    identity = _identity("autoencoder", config, dataset, seed, budget, ae_config)
    tokenizer = _tokenizer()
    training = make_training(ae_config)
    began = time.perf_counter()
    done = _finished(folder, identity)
    if done is not None:
        params = _restore_params(
            folder, training, tokenizer.vocab, _stage_seed(seed, "autoencoder")
        )
        return StageResult("autoencoder", done["metrics"], done["wall_s"], True, params)
    os.makedirs(folder, exist_ok=True)
    texts = corpus.text_corpus(dataset["train"], seed=seed)
    lengths = length_stats(texts["tokens"], ae_config.max_len)
    tokens = _fit_to(texts["tokens"], ae_config.max_len)
    train, heldout = tokens[~texts["heldout"]], tokens[texts["heldout"]]
    corpus_s = time.perf_counter() - began
    stage_seed = _stage_seed(seed, "autoencoder")
    t0 = time.perf_counter()
    state, history = fit(
        training, {"tokens": train}, epochs=budget.ae_epochs, seed=stage_seed,
        run_dir=folder, vocabulary=tokenizer.vocab, checkpoint_every=budget.checkpoint_every,
        eval_data={"tokens": heldout[: budget.eval_examples]}, progress=progress,
    )  # fmt: skip
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = training.model
    decoded = _batched(lambda x: model.reconstruct(state.params, x), heldout, 512)
    kinds = texts["kind"][texts["heldout"]]
    metrics = {
        "heldout": M.sequence_metrics(decoded, heldout),
        "heldout_by_kind": {
            name: M.sequence_metrics(decoded[kinds == k], heldout[kinds == k])
            for k, name in enumerate(corpus.CORPUS_KINDS) if (kinds == k).any()
        },
        "corpus": {"distinct_texts": int(tokens.shape[0]), "train": int(train.shape[0]),
                   "heldout": int(heldout.shape[0]), "lengths": lengths},
        "epochs": budget.ae_epochs,
        "examples_seen": int(history[-1]["step"] * training.config.batch_size) if history
        else None,
        "last_epoch": history[-1] if history else None,
        "seconds": {"corpus": corpus_s, "train": train_s, "eval": time.perf_counter() - t0},
    }  # fmt: skip
    metrics["train_examples_per_s"] = _rate(history, training.config.batch_size, train_s)
    _write_result(folder, identity, metrics, time.perf_counter() - began)
    return StageResult("autoencoder", metrics, time.perf_counter() - began, False, state.params)


def _rate(history, batch_size, seconds):
    if not history or seconds <= 0:
        return None
    return history[-1]["step"] * batch_size / seconds


def _batched(fn, x: np.ndarray, batch: int) -> np.ndarray:
    """fn over fixed-size batches (the last padded with its first row): one compile."""
    outs = []
    for start in range(0, x.shape[0], batch):
        part = x[start : start + batch]
        n = part.shape[0]
        if n < batch:
            part = np.concatenate([part, np.repeat(part[:1], batch - n, 0)])
        outs.append(np.asarray(fn(part))[:n])
    return np.concatenate(outs) if outs else np.zeros((0,), np.float32)


# ---------------------------------------------------------------------------------------
# Stage 2: the latent cache
# ---------------------------------------------------------------------------------------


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
        self.parts.append(_fit_to(np.asarray(tokens), self.length).astype(np.int16))
        return len(self.parts) - 1

    def finish(self):
        every = np.concatenate(self.parts)
        self.texts, inverse = np.unique(every, axis=0, return_inverse=True)
        bounds = np.cumsum([0] + [p.shape[0] for p in self.parts])
        self._inverse = [inverse.reshape(-1)[a:b].astype(np.int32)
                         for a, b in zip(bounds[:-1], bounds[1:], strict=True)]  # fmt: skip

    def ids(self, handle: int) -> np.ndarray:
        return self._inverse[handle]


def cache_latents(config, dataset: Dataset, out: str, seed: int, budget: Budget = Budget(),
                  autoencoder_params=None, splits: Sequence[str] = ("train", HELDOUT),
                  progress: bool = True) -> StageResult:  # fmt: skip
    """Stage 2: the frozen autoencoder's latent of every distinct text of Φ (`llm`
    subgoals) in `splits`, of one sampled random action per recorded step (the EWM's
    balance set, labelled by the strict symbolic step), of every command and goal.
    Writes `<out>/latents/latents.npz`: `texts`, `latents`, `command_latents`, and per
    split the id arrays of Φ."""
    del progress
    config = pipeline_config(config)
    folder = os.path.join(out, "latents")
    identity = _identity("latents", config, dataset, seed, budget, config.autoencoder)
    identity["splits"] = list(splits)
    began = time.perf_counter()
    done = _finished(folder, identity)
    if done is not None:
        return StageResult("latents", done["metrics"], done["wall_s"], True,
                           load_latents(out))  # fmt: skip
    if autoencoder_params is None:
        autoencoder_params = train_autoencoder(config, dataset, out, seed, budget,
                                               progress=False).params  # fmt: skip
    os.makedirs(folder, exist_ok=True)
    tokenizer, world = _tokenizer(), _world()
    tables = tokenizer.tables
    length = config.autoencoder.max_len
    action_length = config.employee.max_len
    render = _render_rows(world, tables, length, action_length)
    table = _TextTable(length)
    arrays: dict[str, np.ndarray] = {}
    handles: dict[str, int] = {}
    stats: dict[str, dict] = {}
    key = jax.random.fold_in(jax.random.key(seed), _STAGE_DOMAIN["latents"])
    for split in splits:
        parts: dict[str, list] = {}
        for rows in corpus.iter_batches(corpus.phi, dataset[split], budget.decomposition,
                                        trajectories=1024, state_form="counts"):  # fmt: skip
            n = rows["goal"].shape[0]
            # A row's random action depends only on (seed, split, trajectory, t).
            split_key = jax.random.fold_in(key, SPLIT_IDS[split])
            out_rows = _batched_tree(
                lambda *a, k=split_key: render(k, *a),
                (rows["trajectory"], rows["t"], rows["state_prev"], rows["state"],
                 rows["action"], rows["commands"].astype(np.int32), rows["goal"]),
                n, 2048,
            )  # fmt: skip
            prev_tok, state_tok, random_tok, recorded_strict, random_strict = out_rows
            for name, value in (
                ("state_prev", prev_tok), ("state", state_tok), ("action", rows["action"]),
                ("random_action", random_tok), ("subgoal", rows["subgoal"]),
                ("commands", rows["commands"]), ("recorded_valid", rows["valid"]),
                ("valid", recorded_strict), ("random_valid", random_strict),
                ("injected", rows["injected"]), ("trajectory", rows["trajectory"]),
                ("t", rows["t"]), ("goal", rows["goal"]),
            ):  # fmt: skip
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
    arrays["latents"] = _batched(encode, table.texts.astype(np.int32), 2048).astype(np.float32)
    arrays["command_latents"] = np.asarray(
        policies.command_latents(models, autoencoder_params, tables), np.float32
    )
    encode_s = time.perf_counter() - t0
    np.savez(os.path.join(folder, LATENTS + ".partial.npz"), **arrays)
    os.replace(os.path.join(folder, LATENTS + ".partial.npz"), os.path.join(folder, LATENTS))
    state_lengths = length_stats(table.texts, length)
    metrics = {
        "distinct_texts": int(table.texts.shape[0]),
        "text_lengths": state_lengths,
        "splits": stats,
        "seconds": {"render": render_s, "encode": encode_s},
        "encode_texts_per_s": table.texts.shape[0] / max(encode_s, 1e-9),
    }
    wall = time.perf_counter() - began
    _write_result(folder, identity, metrics, wall)
    return StageResult("latents", metrics, wall, False, load_latents(out))


SPLIT_IDS = {"train": 0, "valid": 1, "test": 2}


def _batched_tree(fn, args, n: int, batch: int):
    """fn over fixed-size row batches of a tuple of arrays; outputs concatenated."""
    outs = []
    for start in range(0, n, batch):
        part = [np.asarray(a)[start : start + batch] for a in args]
        m = part[0].shape[0]
        if m < batch:
            part = [np.concatenate([p, np.repeat(p[:1], batch - m, 0)]) for p in part]
        outs.append([np.asarray(o)[:m] for o in fn(*part)])
    return [np.concatenate(o) for o in zip(*outs, strict=True)]


def load_latents(out: str) -> dict[str, np.ndarray]:
    with np.load(os.path.join(out, "latents", LATENTS)) as f:
        return {k: f[k] for k in f.files}


# ---------------------------------------------------------------------------------------
# Stage 3: the EWM
# ---------------------------------------------------------------------------------------


def _ewm_data(cache: dict, split: str, which: str, max_commands: int) -> dict:
    """EWM examples of a split: `which` is "recorded", "random" or "both" (recorded then
    random, one random action per recorded state)."""
    latents = cache["latents"]
    parts = []
    for kind in ("recorded", "random") if which == "both" else (which,):
        action = cache[f"{split}__action_id"] if kind == "recorded" else \
            cache[f"{split}__random_action_id"]  # fmt: skip
        valid = cache[f"{split}__valid"] if kind == "recorded" else cache[f"{split}__random_valid"]
        parts.append((cache[f"{split}__state_prev_id"], cache[f"{split}__state_id"], action,
                      cache[f"{split}__commands"], valid))  # fmt: skip
    sp, s, a, c, v = (np.concatenate(x) for x in zip(*parts, strict=True))
    return {
        **_command_rows(cache["command_latents"], c.astype(np.int32), max_commands),
        "state_prev": Gather(latents, sp),
        "state": Gather(latents, s),
        "action": Gather(latents, a),
        "valid": v.astype(bool),
    }


def _ewm_predict(ewm, params, data: dict, batch: int = 256) -> np.ndarray:
    n = len(data["valid"])
    out = []
    for start in range(0, n, batch):
        rows = {k: np.asarray(v[start : start + batch]) for k, v in data.items() if k != "valid"}
        out.append(np.asarray(ewm.logit(params, EWMInputs.from_batch(rows))) >= 0)
    return np.concatenate(out) if out else np.zeros(0, bool)


def train_ewm(config, dataset: Dataset, out: str, seed: int, budget: Budget = Budget(),
              progress: bool = True) -> StageResult:  # fmt: skip
    """Stage 3: the EWM on a subset of the train split's recorded transitions plus one
    random action per recorded state; metrics vs the strict symbolic step on held-out
    recorded transitions and held-out random actions."""
    config = pipeline_config(config)
    folder = os.path.join(out, "ewm")
    identity = _identity("ewm", config, dataset, seed, budget, config.ewm)
    tokenizer = _tokenizer()
    began = time.perf_counter()
    cache = cache_latents(config, dataset, out, seed, budget, progress=False).params
    train = _ewm_data(cache, "train", "both", config.ewm.max_commands)
    index = _subset(len(train["valid"]), budget.ewm_examples, _stage_seed(seed, "ewm"))
    train = _select(train, index)
    batch_size = config.ewm.batch_size
    training = make_training(config.ewm, max(len(index) // batch_size, 1))
    done = _finished(folder, identity)
    if done is not None:
        params = _restore_params(folder, training, tokenizer.vocab, _stage_seed(seed, "ewm"))
        return StageResult("ewm", done["metrics"], done["wall_s"], True, params)
    os.makedirs(folder, exist_ok=True)
    held = {
        kind: _select(d, _subset(len(d["valid"]), budget.eval_examples, seed))
        for kind in ("recorded", "random")
        for d in [_ewm_data(cache, HELDOUT, kind, config.ewm.max_commands)]
    }
    t0 = time.perf_counter()
    state, history = fit(
        training, train, epochs=budget.ewm_epochs, seed=_stage_seed(seed, "ewm"),
        run_dir=folder, vocabulary=tokenizer.vocab, checkpoint_every=budget.checkpoint_every,
        eval_data=_select(held["recorded"], np.arange(min(512, len(held["recorded"]["valid"])))),
        progress=progress,
    )  # fmt: skip
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = training.model
    metrics = {
        f"heldout_{kind}": M.validity_metrics(_ewm_predict(model, state.params, d), d["valid"])
        for kind, d in held.items()
    }
    metrics |= {
        "train_examples": int(len(index)),
        "train_invalid_share": float(1 - train["valid"].mean()),
        "epochs": budget.ewm_epochs,
        "last_epoch": history[-1] if history else None,
        "train_examples_per_s": _rate(history, batch_size, train_s),
        "seconds": {"train": train_s, "eval": time.perf_counter() - t0},
    }
    wall = time.perf_counter() - began
    _write_result(folder, identity, metrics, wall)
    return StageResult("ewm", metrics, wall, False, state.params)


# ---------------------------------------------------------------------------------------
# Stage 4: employee imitation and its milestones
# ---------------------------------------------------------------------------------------


def _employee_data(cache: dict, split: str, max_commands: int, action_length: int) -> dict:
    latents = cache["latents"]
    return {
        **_command_rows(
            cache["command_latents"], cache[f"{split}__commands"].astype(np.int32), max_commands
        ),  # fmt: skip
        "goal": Gather(latents, cache[f"{split}__subgoal_id"]),
        "state_prev": Gather(latents, cache[f"{split}__state_prev_id"]),
        "state": Gather(latents, cache[f"{split}__state_id"]),
        "tokens": cache["texts"][cache[f"{split}__action_id"], :action_length].astype(np.int32),
        # The autoencoder's latent of the target action (the latent-matching term's target).
        "target_latent": Gather(latents, cache[f"{split}__action_id"]),
    }


def _rollout_models(config: ModelsConfig, width: int) -> policies.Models:
    """The models as the rollouts run them: the command axis cut to the data's width
    (exact, see the module docstring); parameters are unchanged."""
    narrow = lambda c: dataclasses.replace(c, max_commands=width)  # noqa: E731
    return policies.Models.from_config(
        dataclasses.replace(
            config,
            ewm=narrow(config.ewm),
            employee=narrow(config.employee),
            manager=narrow(config.manager),
        )  # fmt: skip
    )


def _phi0_starts(dataset: Dataset, world, n: int, seed: int, split_name: str = HELDOUT,
                 decomposition: str = DECOMPOSITION, exclude_held: bool = False):  # fmt: skip
    """A seeded subset of a split's Φ0 starts: env states (prev, current) at each
    subtrajectory's start, replayed in the true env, with the shown / true subgoal. With
    `exclude_held`, starts that already hold their subgoal are left out."""
    split = dataset[split_name]
    rows = corpus.phi0(split, decomposition, state_form="counts")
    candidates = np.arange(rows["goal"].shape[0])
    if exclude_held:
        # f_sg on the sparse subgoal: every listed item held in at least its count.
        items = rows["subgoal_items"]
        held_counts = np.take_along_axis(rows["state"], np.maximum(items, 0), 1)
        reached = np.all((items < 0) | (held_counts >= rows["subgoal_counts"]), -1)
        candidates = candidates[~reached]
    pick = candidates[_subset(candidates.size, n, seed)]
    rows = {k: v[pick] for k, v in rows.items()}
    demos = split.demos
    traj = rows["trajectory"].astype(np.int64)
    task = Task(
        goal=jnp.asarray(rows["goal"], jnp.int32),
        commands=jnp.asarray(rows["commands"], jnp.int32),
        n_commands=jnp.asarray((rows["commands"] >= 0).sum(1), jnp.int32),
    )
    actions = jax.tree.map(lambda x: x[traj], demos.actions())
    steps = int(rows["start"].max(initial=0)) + 1
    prev, state = M.replay_to(world, task, actions, jnp.asarray(rows["start"]), steps=steps)
    counts = jnp.asarray(rows["subgoal_counts"], jnp.int32)
    true = dense_subgoals(jnp.asarray(rows["subgoal_items"], jnp.int32), counts, world.n_items)
    shown = shown_items(decomposition, rows["subgoal_items"], world.n_items)
    seen = dense_subgoals(jnp.asarray(shown, jnp.int32), counts, world.n_items)
    replayed_ok = bool(np.all(np.asarray(state.counts) == rows["state"]))
    return prev, state, seen, true, rows, replayed_ok


def train_employee(config, dataset: Dataset, out: str, seed: int, budget: Budget = Budget(),
                   progress: bool = True) -> StageResult:  # fmt: skip
    """Stage 4: employee imitation (BC) on Φ from cached latents, the decoder copied from
    the autoencoder; metrics: held-out token accuracy / exact match, the imitation-only
    employee's subgoal success from held-out Φ0 starts in the true env (greedy, <= 8
    steps), the EWM's accuracy on actions sampled from this employee and the rate at which
    an EWM replay of the same actions leaves the true env's state."""
    config = pipeline_config(config)
    folder = os.path.join(out, "employee")
    identity = _identity("employee", config, dataset, seed, budget, config.employee)
    tokenizer = _tokenizer()
    began = time.perf_counter()
    ae_params = train_autoencoder(config, dataset, out, seed, budget, progress=False).params
    ewm_params = train_ewm(config, dataset, out, seed, budget, progress=False).params
    training = make_training(config.employee)
    stage_seed = _stage_seed(seed, "employee")
    done = _finished(folder, identity)
    if done is not None:
        params = _restore_params(folder, training, tokenizer.vocab, stage_seed)
        return StageResult("employee", done["metrics"], done["wall_s"], True, params)
    os.makedirs(folder, exist_ok=True)
    cache = cache_latents(config, dataset, out, seed, budget, progress=False).params
    max_commands = config.employee.max_commands
    train = _employee_data(cache, "train", max_commands, config.employee.max_len)
    train = _select(train, _subset(len(train["tokens"]), budget.employee_examples, stage_seed))
    held = _employee_data(cache, HELDOUT, max_commands, config.employee.max_len)
    held = _select(held, _subset(len(held["tokens"]), budget.eval_examples, seed))
    fresh = training.model.init(init_key(stage_seed))
    start = training.state_from_params(
        init_decoder_from_autoencoder(fresh, ae_params, config.employee, config.autoencoder)
    )
    batch_size = min(config.employee.batch_size, len(train["tokens"]))
    t0 = time.perf_counter()
    state, history = fit(
        training, train, epochs=budget.employee_epochs, seed=stage_seed, state=start,
        batch_size=batch_size, run_dir=folder, vocabulary=tokenizer.vocab,
        checkpoint_every=budget.checkpoint_every,
        eval_data=_select(held, np.arange(min(256, len(held["tokens"])))), progress=progress,
    )  # fmt: skip
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics: dict = {"heldout_phi": evaluate(training, state.params, held)}
    eval_phi_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics |= employee_milestones(config, dataset, state.params, ae_params, ewm_params,
                                   cache["command_latents"], budget, seed)  # fmt: skip
    metrics |= {
        "train_examples": int(len(train["tokens"])),
        "epochs": budget.employee_epochs,
        "last_epoch": history[-1] if history else None,
        "train_examples_per_s": _rate(history, batch_size, train_s),
        "seconds": {"train": train_s, "eval_phi": eval_phi_s,
                    "rollouts": time.perf_counter() - t0},
    }  # fmt: skip
    wall = time.perf_counter() - began
    _write_result(folder, identity, metrics, wall)
    return StageResult("employee", metrics, wall, False, state.params)


def employee_milestones(
    config: ModelsConfig, dataset: Dataset, employee_params, ae_params, ewm_params,
    command_latents, budget: Budget, seed: int,
) -> dict:  # fmt: skip
    """The rollout figures of stage 4 (see `train_employee`)."""
    tokenizer, world = _tokenizer(), _world()
    tables = tokenizer.tables
    prev, state, seen, true, rows, replayed_ok = _phi0_starts(
        dataset, world, budget.eval_starts, seed, decomposition=budget.decomposition
    )
    width = int(np.asarray(rows["commands"]).shape[1])
    models = _rollout_models(config, width)
    params = policies.AgentParams(
        autoencoder=ae_params, ewm=ewm_params, employee=employee_params, manager=None,
        command_latents=jnp.asarray(command_latents),
    )  # fmt: skip
    key = jax.random.fold_in(jax.random.key(seed), 100 + _STAGE_DOMAIN["employee"])
    out = {"phi0_starts": int(seen.shape[0]), "phi0_replay_matches_dataset": replayed_ok}
    unknown = [m for m in budget.rollout_modes if m not in ("greedy", "sampled")]
    if unknown:
        raise ConfigError(f"unknown rollout mode(s) {unknown}; valid: greedy, sampled")
    for mode in budget.rollout_modes:
        greedy = mode == "greedy"
        trace = M.employee_env_rollouts(
            models, params, tables, world, prev, state, seen, true, key, greedy=greedy,
            max_steps=budget.rollout_steps,
        )  # fmt: skip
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
        predicted = _ewm_on_views(models, params, tables, trace, active)
        entry["ewm_vs_strict_env"] = M.validity_metrics(predicted, strict)
        entry["ewm_vs_true_env"] = M.validity_metrics(predicted, np.asarray(trace.valid)[active])
        replay = M.ewm_replay(models, params, tables, world, prev, state, trace)
        entry["ewm_replay_divergence"] = float(replay["diverged"].mean())
        out[f"employee_{mode}"] = entry
    return out


def _ewm_on_views(models, params, tables, trace, active) -> np.ndarray:
    """EWM validity decisions for the executed steps, from the states the employee saw."""

    def one(view, tokens):
        inputs = policies.employee_inputs(models, params, tables, view)
        ewm_inputs = EWMInputs(commands=inputs.commands, command_mask=inputs.command_mask,
                               state_prev=inputs.state_prev, state=inputs.state,
                               action=policies.encode_tokens(models, params, tokens))  # fmt: skip
        parseable = parse_action(tables, tokens).kind
        ok = (parseable == ActionKind.GET) | (parseable == ActionKind.CRAFT)
        return (models.ewm.logit(params.ewm, ewm_inputs) > 0) & ok

    flat = jax.tree.map(lambda x: np.asarray(x)[active], trace.view)
    tokens = np.asarray(trace.tokens)[active]
    return np.asarray(jax.jit(jax.vmap(one))(flat, tokens))


# ---------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------


IMITATION_STAGES = STAGES[:4]


def stage_functions() -> dict:
    """Every stage's function by name (the later ones live in `rl.py` and `final_eval.py`)."""
    from scope_jax.pipeline import final_eval, rl

    return {
        "autoencoder": train_autoencoder, "latents": cache_latents, "ewm": train_ewm,
        "employee": train_employee, "employee_cem": rl.train_employee_cem,
        "manager": rl.train_manager, "manager_cem": rl.train_manager_cem,
        "evaluation": final_eval.run_evaluation,
    }  # fmt: skip


def run_stages(
    config, dataset: Dataset, out: str, seed: int, budget: Budget = Budget(),
    stages: Sequence[str] = IMITATION_STAGES, progress: bool = True,
) -> dict[str, StageResult]:  # fmt: skip
    """Run (or skip, when finished) each of `stages` in order (a stage runs the earlier
    ones it needs itself); returns their results."""
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ConfigError(f"unknown stage(s) {', '.join(unknown)}; valid: {', '.join(STAGES)}")
    config = pipeline_config(config)
    results = {}
    functions = stage_functions()
    for name in STAGES:
        if name in stages:
            results[name] = functions[name](config, dataset, out, seed, budget,
                                            progress=progress)  # fmt: skip
    return results
