"""Training: determinism, exact resumption, checkpoint checks, weighted NLL, schedules."""

import dataclasses
import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.models import preset
from scope_jax.training import (
    CheckpointMismatchError,
    evaluate,
    fit,
    make_training,
    restore_checkpoint,
    save_checkpoint,
)
from scope_jax.training.loops import epoch_batches
from scope_jax.training.steps import ewm_optimizer
from scope_jax.training.synthetic import random_texts, synthetic_batch

V = 40
VOCAB = ["<pad>", "<bos>", "<eos>", "<unk>"] + [f"w{i}" for i in range(4, V)]
QUICK = preset("quick", V)
# The same small configs as tests/test_models.py, so compiled steps are shared.
AE_CFG = dataclasses.replace(QUICK.autoencoder, max_len=8)
EWM_CFG = dataclasses.replace(QUICK.ewm, max_commands=6)
# lr 1e-3: the preset's 1e-4 assumes a decoder started from the autoencoder; from
# scratch it would need ~10x the steps in the learning test.
POLICY_CFG = dataclasses.replace(QUICK.employee, max_commands=6, max_len=8, learning_rate=1e-3)
CONFIGS = {"autoencoder": AE_CFG, "ewm": EWM_CFG, "employee": POLICY_CFG}


def _data(model, n, seed=0):
    return synthetic_batch(model, CONFIGS[model], seed, batch_size=n)


def _equal_trees(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(x, y), a, b)))


@pytest.mark.parametrize("model", ["autoencoder", "ewm", "employee"])
def test_same_seed_same_parameters_bit_for_bit(model):
    steps_per_epoch = 3
    training = make_training(CONFIGS[model], steps_per_epoch)
    # Batch shapes as in the other tests, so the compiled steps are shared.
    batch_size = 40 if model == "autoencoder" else 4
    data = _data(model, batch_size * steps_per_epoch)

    def run(seed):
        return fit(training, data, epochs=1, seed=seed, batch_size=batch_size, progress=False)[0]

    first, second, other = run(0), run(0), run(1)
    assert int(first.step) == steps_per_epoch
    assert _equal_trees(first.params, second.params)
    assert _equal_trees(first.opt_state, second.opt_state)
    assert not _equal_trees(first.params, other.params)


def test_policy_imitation_learns_goal_conditioned_texts():
    """8 goals, each with its own target text, amid random commands and states: the greedy
    policy (z = mu) must reproduce the text of each goal, so the goal's latent has to flow
    through the masked LSTM, mu and the decoder."""
    config = POLICY_CFG
    training = make_training(config)
    rng = np.random.default_rng(0)
    data = _data("employee", 64)
    goals = rng.standard_normal((8, config.latent_dim), np.float32)
    texts = random_texts(rng, 8, config.max_len, V, min_len=2)
    data["goal"], data["tokens"] = goals[np.arange(64) % 8], texts[np.arange(64) % 8]
    state, history = fit(training, data, epochs=20, seed=0, batch_size=4, progress=False)
    result = evaluate(training, state.params, data, batch_size=64)
    assert result["exact_match"] > 0.9, result
    assert history[-1]["train_nll"] < history[0]["train_nll"] / 3


class Interrupted(Exception):
    pass


def _records(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [{k: v for k, v in json.loads(line).items() if k != "elapsed_s"} for line in f]


def test_resumed_run_ends_bit_identical(tmp_path):
    """Kill training mid-epoch (after the step-8 checkpoint, at step 10), resume from the
    directory, and end exactly where an uninterrupted run ends: params, optimiser state
    and the logged metrics."""
    training = make_training(POLICY_CFG)
    data = _data("employee", 24)
    kwargs = dict(epochs=3, seed=3, batch_size=4, vocabulary=VOCAB, progress=False)
    kwargs |= dict(checkpoint_every=4)

    reference, _ = fit(training, data, run_dir=tmp_path / "reference", **kwargs)

    def crash(step, metrics):
        if step == 10:
            raise Interrupted

    run_dir = tmp_path / "interrupted"
    with pytest.raises(Interrupted):
        fit(training, data, run_dir=run_dir, on_step=crash, **kwargs)
    assert len(_records(run_dir)) == 1  # epoch 1 was logged before the crash
    resumed, history = fit(training, data, run_dir=run_dir, **kwargs)

    assert int(resumed.step) == int(reference.step) == 18
    assert _equal_trees(resumed.params, reference.params)
    assert _equal_trees(resumed.opt_state, reference.opt_state)
    assert [r["epoch"] for r in history] == [2, 3]  # the resumed run did epochs 2 and 3 only
    assert _records(run_dir) == _records(tmp_path / "reference")

    # The same directory with another seed would shuffle differently: refused.
    with pytest.raises(CheckpointMismatchError, match="seed"):
        fit(training, data, run_dir=run_dir, **(kwargs | {"seed": 4, "epochs": 4}))


def test_checkpoint_refuses_other_config_or_vocabulary(tmp_path):
    training = make_training(AE_CFG)
    state = training.init(jax.random.key(0))
    save_checkpoint(tmp_path, state, config=AE_CFG, vocabulary=VOCAB)
    restored, _ = restore_checkpoint(tmp_path, state, config=AE_CFG, vocabulary=VOCAB)
    assert _equal_trees(restored, state)

    wider = dataclasses.replace(AE_CFG, hidden_dim=256)
    with pytest.raises(CheckpointMismatchError, match="config.hidden_dim: checkpoint has 128"):
        restore_checkpoint(tmp_path, state, config=wider, vocabulary=VOCAB)
    renamed = VOCAB[:10] + ["apple"] + VOCAB[11:]
    with pytest.raises(CheckpointMismatchError, match="first at id 10: checkpoint has 'w10'"):
        restore_checkpoint(tmp_path, state, config=AE_CFG, vocabulary=renamed)
    with pytest.raises(CheckpointMismatchError, match="config.type: checkpoint has"):
        restore_checkpoint(tmp_path, state, config=EWM_CFG, vocabulary=VOCAB)
    with pytest.raises(ValueError, match="vocabulary has 39 tokens but config.vocab_size is 40"):
        save_checkpoint(tmp_path, state, config=AE_CFG, vocabulary=VOCAB[:-1])


def test_policy_step_freezes_shared_embedding_and_softmax():
    training = make_training(POLICY_CFG)
    start = training.init(jax.random.key(0))
    batch = _data("employee", 4)
    state, metrics = training.train_step(start, batch, jax.random.key(1))
    assert np.isfinite(metrics["loss"])
    for part in ("embed", "out"):
        assert _equal_trees(state.params["decoder"][part], start.params["decoder"][part])
    for part in ("trunk", "mu", "log_sigma"):
        assert not _equal_trees(state.params[part], start.params[part])
    assert not _equal_trees(state.params["decoder"]["lstm"], start.params["decoder"]["lstm"])


def test_weighted_nll_ignores_zero_weight_examples():
    """Weight 0 removes an example exactly; weights are relative (normalised by their sum)."""
    training = make_training(POLICY_CFG)
    start = training.init(jax.random.key(0))
    batch = _data("employee", 4)
    key = jax.random.key(2)

    def params_after(batch, weight):
        return training.train_step(start, batch | {"weight": np.asarray(weight)}, key)[0].params

    base = params_after(batch, [1.0, 1.0, 1.0, 0.0])
    other = _data("employee", 4, seed=9)
    garbage = {k: np.concatenate([batch[k][:3], other[k][3:]]) for k in batch}
    assert _equal_trees(params_after(garbage, [1.0, 1.0, 1.0, 0.0]), base)
    assert not _equal_trees(params_after(batch, [1.0, 1.0, 1.0, 1.0]), base)
    scaled = params_after(batch, [3.0, 3.0, 3.0, 0.0])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), scaled, base)


def test_ewm_learning_rate_halves_every_50_epochs():
    """Adam's first steps on a constant gradient move each weight by the learning rate."""
    optimizer = ewm_optimizer(EWM_CFG, steps_per_epoch=2)
    params = {"w": jnp.zeros(3)}
    grads = {"w": jnp.ones(3)}
    opt_state = optimizer.init(params)
    sizes = []
    for _ in range(202):
        updates, opt_state = optimizer.update(grads, opt_state, params)
        sizes.append(float(-updates["w"][0]))
    lr = EWM_CFG.learning_rate
    np.testing.assert_allclose(sizes[0], lr, rtol=1e-3)
    np.testing.assert_allclose(sizes[99], lr, rtol=1e-3)  # epoch 49
    np.testing.assert_allclose(sizes[100], lr / 2, rtol=1e-3)  # epoch 50
    np.testing.assert_allclose(sizes[201], lr / 4, rtol=1e-3)  # epoch 100


def test_epoch_order_is_a_function_of_seed_and_epoch():
    a = epoch_batches(seed=5, epoch=2, n=23, batch_size=4)
    assert a.shape == (5, 4) and len(set(a.ravel().tolist())) == 20
    np.testing.assert_array_equal(a, epoch_batches(seed=5, epoch=2, n=23, batch_size=4))
    assert not np.array_equal(a, epoch_batches(seed=5, epoch=3, n=23, batch_size=4))
    assert not np.array_equal(a, epoch_batches(seed=6, epoch=2, n=23, batch_size=4))


class _CountingTraining(NamedTuple):
    """A stand-in with an eval step that needs no compilation."""

    config: object
    name: str = "stub"

    @staticmethod
    def eval_step(params, batch):
        hits = batch["x"] % 3 == 0
        return {"rate": (hits.sum(), len(hits)), "never": (0.0, 0.0)}


def test_evaluate_divides_summed_counts():
    data = {"x": np.arange(10)}
    config = dataclasses.replace(AE_CFG, batch_size=4)  # batches of 4, 4, 2
    result = evaluate(_CountingTraining(config), None, data)
    assert result["rate"] == pytest.approx(4 / 10)  # 0, 3, 6, 9; a mean of batch rates is 5/12
    assert np.isnan(result["never"])


def test_dataset_arrays_must_agree_in_length():
    training = make_training(AE_CFG)
    with pytest.raises(ValueError, match="fewer than one batch"):
        fit(training, {"tokens": np.zeros((3, 8), np.int32)}, epochs=1, seed=0, progress=False)
    with pytest.raises(ValueError, match="weight has 5"):
        evaluate(training, None, {"tokens": np.zeros((4, 8)), "weight": np.zeros(5)})


@pytest.mark.parametrize("model", ["autoencoder", "ewm", "employee", "manager"])
def test_synthetic_batches_fit_the_models(model):
    config = getattr(QUICK, model)
    batch = synthetic_batch(model, config, seed=0)
    assert all(len(v) == config.batch_size for v in batch.values())
    if "tokens" in batch:
        assert batch["tokens"].shape[1] == config.max_len and batch["tokens"].max() < V
        assert (batch["tokens"][:, -1] == 0).all()  # room for the EOS
    if "commands" in batch:
        assert batch["commands"].shape[1:] == (config.max_commands, config.latent_dim)
        assert batch["command_mask"].any(1).all()
