"""Models: configs, parameter counts, masking, code-path consistency, vmap, learning."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.models import (
    EWM,
    Autoencoder,
    EWMInputs,
    Policy,
    PolicyInputs,
    count_params,
    init_decoder_from_autoencoder,
    preset,
)
from scope_jax.models.autoencoder import exact_match, reconstruction_loss
from scope_jax.models.config import (
    BOS,
    EOS,
    PAD,
    config_differences,
    config_from_dict,
    config_to_dict,
)
from scope_jax.models.text import MaskedLSTM, decoder_targets, shift_right
from scope_jax.training.loops import evaluate, fit
from scope_jax.training.steps import make_training
from scope_jax.training.synthetic import random_texts

V = 40
QUICK = preset("quick", V)
AE_CFG = dataclasses.replace(QUICK.autoencoder, max_len=8)
EWM_CFG = dataclasses.replace(QUICK.ewm, max_commands=6)
# lr 1e-3: the preset's 1e-4 assumes a decoder started from the autoencoder; from
# scratch it would need ~10x the steps in the learning test.
POLICY_CFG = dataclasses.replace(QUICK.employee, max_commands=6, max_len=8, learning_rate=1e-3)


@pytest.fixture(scope="module")
def ae_params():
    return Autoencoder(AE_CFG).init(jax.random.key(0))


def _task(seed, batch, config, n_commands=None):
    rng = np.random.default_rng(seed)
    m, d = config.max_commands, config.latent_dim
    n = np.full((batch, 1), n_commands) if n_commands else rng.integers(1, m + 1, (batch, 1))
    normal = lambda *shape: jnp.asarray(rng.standard_normal(shape, np.float32))  # noqa: E731
    return dict(
        commands=normal(batch, m, d),
        command_mask=jnp.asarray(np.arange(m) < n),
        state_prev=normal(batch, d),
        state=normal(batch, d),
        extra=normal(batch, d),
    )


def _policy_inputs(seed, batch=4, n_commands=None):
    t = _task(seed, batch, POLICY_CFG, n_commands)
    return PolicyInputs(t["commands"], t["command_mask"], t["extra"], t["state_prev"], t["state"])


def _ewm_inputs(seed, batch=4, n_commands=None):
    t = _task(seed, batch, EWM_CFG, n_commands)
    return EWMInputs(t["commands"], t["command_mask"], t["state_prev"], t["state"], t["extra"])


def _texts(seed, n, width=8, min_len=1):
    return random_texts(np.random.default_rng(seed), n, width, V, min_len)


# --- configs and parameter counts -------------------------------------------------------


def test_paper_preset_is_appendix_b():
    c = preset("paper", 583)
    ae, ewm, emp, man = c.autoencoder, c.ewm, c.employee, c.manager
    assert (ae.embed_dim, ae.hidden_dim, ae.latent_dim, ae.max_len) == (256, 512, 64, 30)
    assert (ae.learning_rate, ae.batch_size) == (1e-3, 128)
    assert (ewm.n_layers, ewm.d_model, ewm.n_heads, ewm.ff_dim, ewm.dropout) == (
        2,
        256,
        8,
        1024,
        0.1,
    )
    assert (ewm.learning_rate, ewm.weight_decay, ewm.lr_halve_every_epochs, ewm.batch_size) == (
        3e-4, 1e-5, 50, 64,
    )  # fmt: skip
    for p in (emp, man):
        assert (p.hidden_dim, p.dropout, p.latent_dim, p.learning_rate) == (512, 0.1, 64, 1e-4)
    assert (emp.batch_size, man.batch_size) == (256, 16)


# What the CPU presets change besides widths, each documented in models/config.py: the
# autoencoder's batch and lr, imitation's lr, batch and latent-matching term, and the two
# architectural additions (the latent at every decoder step, the context at every step of
# the policy's LSTM). The paper preset has none of them.
CPU_PRESET_FIELDS = {
    "autoencoder": {"batch_size", "learning_rate", "latent_every_step"},
    "employee": {
        "learning_rate",
        "batch_size",
        "latent_match_weight",
        "latent_every_step",
        "context_every_step",
    },
    "manager": {
        "learning_rate",
        "batch_size",
        "latent_match_weight",
        "latent_every_step",
        "context_every_step",
    },
    "ewm": set(),
}


@pytest.mark.parametrize("name", ["cpu", "quick"])
def test_small_presets_keep_the_algorithm(name):
    """Widths shrink; depths, dropout, lengths and the EWM's optimiser stay; only the
    listed, documented CPU settings differ."""
    paper, small = preset("paper", 583), preset(name, 583)
    for part in ("autoencoder", "ewm", "employee", "manager"):
        p, s = getattr(paper, part), getattr(small, part)
        widths = {"embed_dim", "hidden_dim", "latent_dim", "d_model", "n_heads", "ff_dim"}
        widths |= {"decoder_hidden_dim"} | CPU_PRESET_FIELDS[part]
        for field in dataclasses.fields(p):
            if field.name not in widths:
                assert getattr(p, field.name) == getattr(s, field.name), (part, field.name)
    assert small.autoencoder.hidden_dim < paper.autoencoder.hidden_dim
    # The paper preset is Appendix B: the NLL alone, none of the CPU additions.
    assert paper.employee.latent_match_weight == 0.0
    assert not paper.employee.context_every_step and not paper.autoencoder.latent_every_step


def test_bad_preset_and_vocab_are_named():
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        preset("gpu", 100)
    with pytest.raises(ValueError, match="vocab_size"):
        preset("paper", 2)


def test_config_round_trip_and_differences():
    c = preset("cpu", 583)
    assert config_from_dict(config_to_dict(c)) == c
    other = dataclasses.replace(c.ewm, n_heads=2)
    diffs = config_differences(config_to_dict(c.ewm), config_to_dict(other))
    assert diffs == ["n_heads: checkpoint has 2, expected 4"]


@pytest.mark.parametrize("vocab", [583, 750, 1000, 1800])
def test_paper_parameter_count_near_11_04m(vocab):
    counts = count_params("paper", vocab)
    parts = sum(counts[k]["params"] for k in ("autoencoder", "ewm", "employee", "manager"))
    assert counts["total"] == parts
    assert 0.9 <= counts["total"] / 11.04e6 <= 1.1, counts["total"]
    # The EWM does not depend on the vocabulary: 2 blocks of 789,760 + projection etc.
    assert counts["ewm"]["params"] == 1_598_209


def test_sharing_text_io_counts_embedding_and_softmax_once():
    vocab = 583
    shared = preset("paper", vocab)
    unshared = dataclasses.replace(
        shared,
        employee=dataclasses.replace(shared.employee, share_text_io=False),
        manager=dataclasses.replace(shared.manager, share_text_io=False),
    )
    io = vocab * 256 + 512 * vocab + vocab  # embedding + output kernel + bias
    assert count_params(shared)["employee"]["shared"] == io
    assert count_params(unshared)["total"] - count_params(shared)["total"] == 2 * io


# --- shared text blocks --------------------------------------------------------------


def test_masked_lstm_skips_masked_steps_anywhere():
    """[a, x, b] with x masked must give exactly what [a, b] gives."""
    x = np.random.default_rng(1).standard_normal((2, 3, 5), np.float32)
    lstm = MaskedLSTM(7)
    params = lstm.init(jax.random.key(1), x, jnp.ones((2, 3), bool))
    apply = jax.jit(lstm.apply)
    (c1, h1), _ = apply(params, x, jnp.array([[1, 0, 1], [1, 0, 1]], bool))
    (c2, h2), _ = apply(params, x[:, ::2], jnp.ones((2, 2), bool))
    np.testing.assert_allclose(h1, h2, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(c1, c2, rtol=1e-6, atol=1e-6)
    (_, h3), _ = apply(params, x, jnp.ones((2, 3), bool))
    assert not np.allclose(h1, h3)


def test_decoder_targets_place_one_eos():
    tokens = jnp.array([[5, 6, 0, 0], [5, 6, 7, 8], [5, EOS, 0, 0]])
    targets, mask = decoder_targets(tokens)
    np.testing.assert_array_equal(targets, [[5, 6, EOS, 0], [5, 6, 7, 8], [5, EOS, 0, 0]])
    np.testing.assert_array_equal(mask, [[1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 0, 0]])
    np.testing.assert_array_equal(shift_right(targets)[0], [BOS, 5, 6, EOS])


def test_reconstruction_loss_ignores_padding():
    rng = np.random.default_rng(2)
    targets, mask = decoder_targets(jnp.array([[5, 6, 0, 0, 0]]))
    logits = rng.standard_normal((1, 5, V), np.float32)
    noisy = logits.copy()
    noisy[:, 3:] = 100.0 * rng.standard_normal((1, 2, V))
    loss = jax.jit(reconstruction_loss)
    a, ma = loss(logits, targets, mask)
    b, mb = loss(noisy, targets, mask)
    assert a == b and ma == mb


# --- autoencoder -----------------------------------------------------------------------


def test_encode_ignores_padding_width_and_batching(ae_params):
    ae = Autoencoder(AE_CFG)
    short = _texts(3, 4, 8)
    wide = jnp.pad(short, ((0, 0), (0, 7)))
    z_short, z_wide = ae.encode(ae_params, short), ae.encode(ae_params, wide)
    np.testing.assert_allclose(z_short, z_wide, rtol=1e-6, atol=1e-6)
    # One text without a batch axis (vmap) encodes as it does inside a batch.
    vmapped = jax.vmap(ae.encode, in_axes=(None, 0))(ae_params, short)
    np.testing.assert_allclose(vmapped, z_short, rtol=1e-6, atol=1e-6)


def test_greedy_decode_agrees_with_teacher_forcing(ae_params):
    """The step-by-step path and the teacher-forced path use the same parameters: feeding
    the greedy output back as the target makes every argmax reproduce it."""
    ae = Autoencoder(AE_CFG)
    tokens = _texts(4, 4, 8)
    decoded = ae.reconstruct(ae_params, tokens)
    latent = ae.encode(ae_params, tokens)
    logits = jax.jit(ae.module.apply, static_argnames="method")(
        {"params": ae_params}, latent, decoded, method=type(ae.module).decode_logits
    )
    targets, mask = decoder_targets(decoded)
    np.testing.assert_array_equal(jnp.where(mask, jnp.argmax(logits, -1), PAD), targets)
    # After the first EOS everything is PAD.
    after_eos = jnp.cumsum(decoded == EOS, -1) - (decoded == EOS) > 0
    assert jnp.all(jnp.where(after_eos, decoded, PAD) == PAD)


def test_autoencoder_memorises_random_texts():
    """200 random texts of 2-7 tokens: greedy decoding from the latent alone must give
    > 95% of them back exactly (this fails if masking or teacher forcing is off)."""
    training = make_training(AE_CFG)
    data = {"tokens": np.asarray(_texts(5, 200, 8, min_len=2))}
    state, history = fit(training, data, epochs=90, seed=0, batch_size=40, progress=False)
    result = evaluate(training, state.params, data)
    assert result["exact_match"] > 0.95, result
    assert history[-1]["train_loss"] < history[0]["train_loss"]


# --- EWM -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ewm_params():
    return EWM(EWM_CFG).init(jax.random.key(6))


def test_ewm_ignores_padded_commands_and_their_order(ewm_params):
    ewm, params = EWM(EWM_CFG), ewm_params
    inputs = _ewm_inputs(7, n_commands=4)
    base = ewm.logit(params, inputs)
    assert base.shape == (4,)
    garbage = inputs.replace(commands=inputs.commands.at[:, 4:].set(50.0))
    np.testing.assert_allclose(ewm.logit(params, garbage), base, rtol=1e-5, atol=1e-5)
    order = jnp.array([2, 0, 3, 1, 4, 5])
    permuted = inputs.replace(commands=inputs.commands[:, order])
    np.testing.assert_allclose(ewm.logit(params, permuted), base, rtol=1e-4, atol=1e-5)
    changed = inputs.replace(commands=inputs.commands.at[:, 0].set(1.0))
    assert not np.allclose(ewm.logit(params, changed), base)


def test_ewm_dropout_follows_the_key(ewm_params):
    ewm, params = EWM(EWM_CFG), ewm_params
    inputs = _ewm_inputs(8)
    k1, k2 = jax.random.key(1), jax.random.key(2)
    np.testing.assert_array_equal(ewm.logit(params, inputs, k1), ewm.logit(params, inputs, k1))
    assert not np.array_equal(ewm.logit(params, inputs, k1), ewm.logit(params, inputs, k2))
    np.testing.assert_array_equal(ewm.logit(params, inputs), ewm.logit(params, inputs))


# --- policy ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy_and_params():
    policy = Policy(POLICY_CFG)
    return policy, policy.init(jax.random.key(9))


def test_policy_functions_are_jittable_and_vmappable(policy_and_params):
    policy, params = policy_and_params
    inputs = _policy_inputs(10)
    keys = jax.random.split(jax.random.key(11), 4)
    one_by_one = jnp.stack(
        [
            policy.sample(params, keys[i], jax.tree.map(lambda x, i=i: x[i], inputs))
            for i in range(4)
        ]
    )
    vmapped = jax.vmap(policy.sample, in_axes=(None, 0, 0))(params, keys, inputs)
    np.testing.assert_array_equal(vmapped, one_by_one)
    assert vmapped.shape == (4, POLICY_CFG.max_len) and vmapped.dtype == jnp.int32
    greedy = policy.greedy(params, inputs)
    assert greedy.shape == (4, POLICY_CFG.max_len)
    logp = policy.log_prob(params, keys[0], inputs, greedy)
    assert logp.shape == (4,) and jnp.all(logp <= 0) and jnp.all(jnp.isfinite(logp))
    # Another key draws another z (and tokens); the same key the same ones.
    again = jax.vmap(policy.sample, in_axes=(None, 0, 0))(params, keys, inputs)
    np.testing.assert_array_equal(again, vmapped)
    other = jax.vmap(policy.sample, in_axes=(None, 0, 0))(params, keys[::-1], inputs)
    assert not np.array_equal(other, vmapped)


def test_policy_log_prob_matches_step_by_step_decoding(policy_and_params):
    """log_prob (teacher forced) equals the sum of the per-step log-softmax of the
    autoregressive path at z = mu."""
    policy, params = policy_and_params
    module = policy.module
    inputs = _policy_inputs(12)
    tokens = _texts(13, 4, POLICY_CFG.max_len)
    targets, mask = decoder_targets(tokens)
    mu, _ = policy.posterior(params, inputs)
    apply = jax.jit(module.apply, static_argnames="method")
    carry = apply({"params": params}, mu, method=type(module).decoder_carry)
    total, previous = jnp.zeros(4), jnp.full((4,), BOS)
    for t in range(POLICY_CFG.max_len):
        carry, logits = apply({"params": params}, carry, previous, method=type(module).decode_step)
        step_logp = jax.nn.log_softmax(logits)[jnp.arange(4), targets[:, t]]
        total, previous = total + jnp.where(mask[:, t], step_logp, 0.0), targets[:, t]
    np.testing.assert_allclose(policy.log_prob(params, None, inputs, tokens), total, rtol=1e-5)


def test_policy_ignores_padded_commands(policy_and_params):
    policy, params = policy_and_params
    inputs = _policy_inputs(14, n_commands=3)
    garbage = inputs.replace(commands=inputs.commands.at[:, 3:].set(-9.0))
    for a, b in zip(
        policy.posterior(params, inputs), policy.posterior(params, garbage), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_policy_decoder_from_autoencoder_decodes_like_it(ae_params):
    """With the AE's decoder copied in, decoding an AE latent through the policy's decoder
    gives the AE's own greedy decoding."""
    ae, policy = Autoencoder(AE_CFG), Policy(POLICY_CFG)
    params = init_decoder_from_autoencoder(
        policy.init(jax.random.key(15)), ae_params, POLICY_CFG, AE_CFG
    )
    texts = _texts(16, 4, 8)
    np.testing.assert_array_equal(
        policy._decode(params, ae.encode(ae_params, texts), None), ae.reconstruct(ae_params, texts)
    )
    wrong = dataclasses.replace(POLICY_CFG, decoder_hidden_dim=AE_CFG.hidden_dim * 2)
    with pytest.raises(ValueError, match="decoder_hidden_dim=256 does not match .*hidden_dim=128"):
        init_decoder_from_autoencoder(params, ae_params, wrong, AE_CFG)


def test_exact_match_checks_the_stop():
    tokens = jnp.array([[5, 6, 0, 0]])
    assert exact_match(jnp.array([[5, 6, EOS, 0]]), tokens)[0]
    assert not exact_match(jnp.array([[5, 6, 7, EOS]]), tokens)[0]
    assert not exact_match(jnp.array([[5, EOS, 0, 0]]), tokens)[0]
