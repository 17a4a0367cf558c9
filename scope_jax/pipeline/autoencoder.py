"""Stage `autoencoder`: the LSTM autoencoder on the train split's text corpus.

The corpus (`corpus.text_corpus`) holds inventories, subgoals, goals, actions and every
command; 5% of the distinct texts are held out.  Metrics: greedy exact match and token
accuracy on the held-out texts, overall and per kind.
Outputs: the autoencoder's parameters.
"""

from __future__ import annotations

import dataclasses
import time

from scope_jax import keys
from scope_jax.data import corpus
from scope_jax.pipeline import metrics as M
from scope_jax.pipeline.batches import batched, fit_to, length_stats, rate
from scope_jax.pipeline.graph import Stage, StageOutput
from scope_jax.pipeline.setup import load_trained
from scope_jax.text.tokenizer import default_tokenizer
from scope_jax.training import fit, make_training

NAME = "autoencoder"


def _config(ctx, budget):
    ae_config = ctx.config.autoencoder
    if budget.autoencoder.batch_size:
        ae_config = dataclasses.replace(ae_config, batch_size=budget.autoencoder.batch_size)
    return ae_config


def run(ctx, inputs, budget) -> StageOutput:
    del inputs
    ae_config = _config(ctx, budget)
    part = budget.autoencoder
    tokenizer = default_tokenizer()
    training = make_training(ae_config)
    began = time.perf_counter()
    texts = corpus.text_corpus(ctx.dataset["train"], seed=ctx.seed_for(NAME, keys.HELDOUT))
    lengths = length_stats(texts["tokens"], ae_config.max_len)
    tokens = fit_to(texts["tokens"], ae_config.max_len)
    train, heldout = tokens[~texts["heldout"]], tokens[texts["heldout"]]
    corpus_s = time.perf_counter() - began
    t0 = time.perf_counter()
    state, history = fit(
        training,
        {"tokens": train},
        epochs=part.epochs,
        seed=ctx.seed_for(NAME),
        run_dir=ctx.folder(NAME),
        vocabulary=tokenizer.vocab,
        checkpoint_every=budget.checkpoint_every,
        eval_data={"tokens": heldout[: budget.eval_examples]},
        progress=ctx.progress,
    )
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = training.model
    decoded = batched(lambda x: model.reconstruct(state.params, x), heldout, 512)
    kinds = texts["kind"][texts["heldout"]]
    metrics = {
        "heldout": M.sequence_metrics(decoded, heldout),
        "heldout_by_kind": {
            name: M.sequence_metrics(decoded[kinds == k], heldout[kinds == k])
            for k, name in enumerate(corpus.CORPUS_KINDS)
            if (kinds == k).any()
        },
        "corpus": {
            "distinct_texts": int(tokens.shape[0]),
            "train": int(train.shape[0]),
            "heldout": int(heldout.shape[0]),
            "lengths": lengths,
        },
        "epochs": part.epochs,
        "examples_seen": int(history[-1]["step"] * training.config.batch_size) if history else None,
        "last_epoch": history[-1] if history else None,
        "seconds": {"corpus": corpus_s, "train": train_s, "eval": time.perf_counter() - t0},
    }
    metrics["train_examples_per_s"] = rate(history, training.config.batch_size, train_s)
    return StageOutput(state.params, metrics)


def load(ctx, inputs, budget):
    del inputs
    return load_trained(ctx, NAME, _config(ctx, budget))


STAGE = Stage(
    NAME,
    needs=(),
    part="autoencoder",
    reads=("eval_examples",),
    run=run,
    load=load,
    model="autoencoder",
    about=__doc__.splitlines()[0],
)
