"""The pipeline's stages: what each imitation stage writes (on the session's smoke run),
skipping, a refused budget and exact resume (one tiny stage in this process), and the
evaluation functions on hand-made cases."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from scope_jax.data.build import build_dataset
from scope_jax.models.config import preset
from scope_jax.pipeline import autoencoder, batches, budget
from scope_jax.pipeline import metrics as M
from scope_jax.pipeline import stages as S
from scope_jax.pipeline.graph import RESULT, StageMismatchError
from scope_jax.presets import PRESETS

BUDGET = PRESETS["smoke"].budget


@pytest.fixture(scope="module")
def tiny_config(tokenizer):
    c = preset("quick", tokenizer.vocab_size)
    ae = dataclasses.replace(c.autoencoder, embed_dim=16, hidden_dim=32, latent_dim=16,
                             max_len=32, batch_size=32)  # fmt: skip
    ewm = dataclasses.replace(c.ewm, latent_dim=16, d_model=16, n_heads=2, ff_dim=32,
                              batch_size=32)  # fmt: skip
    policy = dataclasses.replace(c.employee, latent_dim=16, hidden_dim=32, embed_dim=16,
                                 decoder_hidden_dim=32, batch_size=32)  # fmt: skip
    return dataclasses.replace(c, preset="tiny", autoencoder=ae, ewm=ewm, employee=policy,
                               manager=policy)  # fmt: skip


@pytest.fixture(scope="module")
def tiny_dataset():
    config = dataclasses.replace(PRESETS["smoke"].data.demos, n_trajectories=64)
    return build_dataset(config, 3, n_train=16, n_valid=8, n_test=0, decompositions=["llm"],
                         preset="smoke")  # fmt: skip


@pytest.fixture(scope="module")
def pipeline(tiny_config, tiny_dataset, tmp_path_factory):
    """The autoencoder stage of a tiny config, in this process: what the skip, budget and
    resume tests below need (the other stages are checked on the session's smoke run)."""
    out = str(tmp_path_factory.mktemp("pipeline"))
    results = S.run_stages(tiny_config, tiny_dataset, out, seed=1, budget=BUDGET,
                           stages=("autoencoder",), progress=False)  # fmt: skip
    return out, results


@pytest.fixture(scope="module")
def smoke_stages(smoke_run):
    """The imitation stages of the session's finished `scope-jax run --preset smoke`,
    loaded from its folder (nothing is retrained): (folder, results, config).  Training
    them again here would compile every stage's programs a second time."""
    from scope_jax.pipeline.trained import load_run

    run = load_run(smoke_run)
    results = S.run_stages(run.config, run.dataset, smoke_run, run.identity["seed"], run.budget,
                           progress=False)  # fmt: skip
    return smoke_run, results, run.config


def test_the_tiny_stage_trains_and_writes_its_checkpoint(pipeline):
    out, results = pipeline
    assert list(results) == ["autoencoder"] and not results["autoencoder"].skipped
    assert os.listdir(os.path.join(out, "autoencoder", "checkpoints"))


def test_every_stage_writes_its_checkpoint_and_metrics(smoke_stages):
    out, results, config = smoke_stages
    assert list(results) == list(S.IMITATION_STAGES)
    for name in ("autoencoder", "ewm", "employee"):
        folder = os.path.join(out, name)
        assert os.listdir(os.path.join(folder, "checkpoints"))
        with open(os.path.join(folder, "metrics.jsonl")) as fp:
            records = [json.loads(line) for line in fp]
        assert records and records[-1]["epoch"] >= 1
        with open(os.path.join(folder, RESULT)) as fp:
            assert json.load(fp)["identity"]["stage"] == name
    ae = results["autoencoder"].metrics
    assert 0.0 <= ae["heldout"]["token_accuracy"] <= 1.0
    assert ae["corpus"]["heldout"] > 0 and ae["corpus"]["lengths"]["cut_share"] == 0.0
    cache = results["latents"].outputs
    # Every id points into the table, and the table's rows are distinct texts.
    for key in ("train__state_id", "train__action_id", "valid__subgoal_id"):
        assert cache[key].min() >= 0 and cache[key].max() < cache["texts"].shape[0]
    assert np.unique(cache["texts"], axis=0).shape[0] == cache["texts"].shape[0]
    assert cache["latents"].shape == (cache["texts"].shape[0], config.autoencoder.latent_dim)
    lat = results["latents"].metrics["splits"]["train"]
    # The strict symbolic label agrees with the recorded validity of the demonstrations.
    assert lat["strict_label_differs_from_recorded"] == 0
    ewm = results["ewm"].metrics["heldout_recorded"]
    assert ewm["n"] == ewm["true_invalid"] + ewm["false_invalid"] + ewm["missed_invalid"] + (
        round(ewm["accuracy"] * ewm["n"]) - ewm["true_invalid"]
    )
    employee = results["employee"].metrics
    assert employee["phi0_replay_matches_dataset"]
    sampled = employee["employee_sampled"]
    assert 0.0 <= sampled["subgoal_success"] <= 1.0
    assert sampled["subgoal_success"] >= sampled["already_reached_at_start"]
    assert 0.0 <= sampled["ewm_replay_divergence"] <= 1.0
    # The EWM is judged at the threshold the world models roll out with (calibrated).
    assert sampled["ewm_threshold"] == results["ewm"].outputs["threshold"]
    # The world model as run (network and strict rules) can only reject more: never more
    # invalid actions missed, never fewer valid ones rejected, on the same actions.
    alone, gated = sampled["ewm_vs_true_env"], sampled["ewm_gated_vs_true_env"]
    assert gated["n"] == alone["n"]
    assert gated["missed_invalid"] <= alone["missed_invalid"]
    assert gated["false_invalid"] >= alone["false_invalid"]


def test_the_cached_state_latent_is_the_encoders(smoke_stages):
    """A Φ row's cached state latent equals encoding its rendered state afresh."""
    _, results, config = smoke_stages
    cache = results["latents"].outputs
    ae = results["autoencoder"].outputs
    from scope_jax.models.autoencoder import Autoencoder

    rows = cache["texts"][cache["train__state_id"][:8]].astype(np.int32)
    fresh = np.asarray(Autoencoder(config.autoencoder).encode(ae, rows))
    np.testing.assert_allclose(cache["latents"][cache["train__state_id"][:8]], fresh, atol=1e-5)


def test_the_managers_checkpoints_measure_as_the_stage_measured_before_and_after(smoke_run):
    """`manager_cem.checkpoint_success` (Fig. 4's points) on the smoke run: iteration 0 is
    the stage's own "before" and the last checkpoint its "after", figure for figure and game
    for game, so the points between are measured as the stage measures."""
    from scope_jax.pipeline import manager_cem
    from scope_jax.pipeline.trained import stage_inputs

    run, ctx, inputs = stage_inputs(smoke_run, manager_cem)
    points = manager_cem.checkpoint_success(ctx, inputs, run.budget)
    with open(os.path.join(smoke_run, manager_cem.NAME, RESULT)) as fp:
        metrics = json.load(fp)["metrics"]
    iterations = [p["iteration"] for p in points]
    assert iterations[0] == 0 and iterations[-1] == metrics["iterations"] and len(points) >= 2
    assert iterations == sorted(set(iterations))
    for point, stage in ((points[0], "heldout_true_env_before"),
                         (points[-1], "heldout_true_env_after")):  # fmt: skip
        measured = metrics[stage]
        for figure in ("success", "subgoal_success", "mwm_success", "mwm_solved", "solved"):
            assert figure in measured, (stage, figure)  # every one is recorded, none skipped
            assert point[figure] == measured[figure], (stage, figure)


def test_the_world_model_variants_start_from_the_stages_own_before_figures(smoke_run):
    """`manager_cem.world_model_variants` (experiments/mwm_agreement.py) on the smoke run:
    its true env and its MWM without changed options are the stage's own "before" figures
    game for game, and each variant runs the options it names."""
    from scope_jax.pipeline import manager_cem
    from scope_jax.pipeline.trained import stage_inputs

    run, ctx, inputs = stage_inputs(smoke_run, manager_cem)
    variants = {"preset": {}, "no-revert": {"revert_unreached": False},
                "true-env-rules": {"world_model": "true_env"}}  # fmt: skip
    out = manager_cem.world_model_variants(ctx, inputs, run.budget, variants)
    with open(os.path.join(smoke_run, manager_cem.NAME, RESULT)) as fp:
        before = json.load(fp)["metrics"]["heldout_true_env_before"]
    assert out["true_env"]["solved"] == before["solved"]
    assert out["true_env"]["success"] == before["success"]
    assert out["preset"]["mwm_solved"] == before["mwm_solved"]
    assert out["preset"]["mwm_success"] == before["mwm_success"] and out["preset"]["options"] == {}
    assert out["no-revert"]["options"] == {"revert_unreached": False}
    assert out["true-env-rules"]["options"] == {"world_model": "true_env"}
    assert all(len(out[n]["mwm_solved"]) == len(before["solved"]) for n in variants)


def test_a_second_call_skips_finished_stages(pipeline, tiny_config, tiny_dataset):
    """What a second call loads from the folder is what the first one trained."""
    out, first = pipeline
    again = S.run_stages(tiny_config, tiny_dataset, out, seed=1, budget=BUDGET,
                         stages=("autoencoder",), progress=False)  # fmt: skip
    assert all(r.skipped for r in again.values())
    dump = lambda m: json.dumps(m, sort_keys=True)  # noqa: E731  (NaN == NaN as text)
    assert dump(again["autoencoder"].metrics) == dump(first["autoencoder"].metrics)
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), first["autoencoder"].outputs,
                        again["autoencoder"].outputs)  # fmt: skip
    assert all(jax.tree.leaves(same))


def test_a_finished_stage_with_another_budget_is_refused(pipeline, tiny_config, tiny_dataset):
    out, _ = pipeline
    other = budget.replace(BUDGET, autoencoder={"epochs": BUDGET.autoencoder.epochs + 1})
    with pytest.raises(StageMismatchError, match="budget"):
        S.run_stages(tiny_config, tiny_dataset, out, seed=1, budget=other,
                     stages=("autoencoder",), progress=False)  # fmt: skip


def test_an_interrupted_stage_resumes_to_the_same_parameters(
    pipeline, tiny_config, tiny_dataset, tmp_path, monkeypatch
):
    _, uninterrupted = pipeline
    real_fit = autoencoder.fit

    def interrupted_fit(*args, **kwargs):
        def stop(step, metrics):
            if step == BUDGET.checkpoint_every * 2 + 1:
                raise KeyboardInterrupt

        return real_fit(*args, **kwargs, on_step=stop)

    monkeypatch.setattr(autoencoder, "fit", interrupted_fit)
    with pytest.raises(KeyboardInterrupt):
        S.run_stages(tiny_config, tiny_dataset, str(tmp_path), 1, BUDGET, ("autoencoder",),
                     progress=False)  # fmt: skip
    assert not os.path.exists(tmp_path / "autoencoder" / RESULT)
    monkeypatch.setattr(autoencoder, "fit", real_fit)
    resumed = S.run_stages(tiny_config, tiny_dataset, str(tmp_path), 1, BUDGET, ("autoencoder",),
                           progress=False)["autoencoder"]  # fmt: skip
    assert not resumed.skipped
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)),
                        uninterrupted["autoencoder"].outputs, resumed.outputs)  # fmt: skip
    assert all(jax.tree.leaves(same))
    assert resumed.metrics["heldout"] == uninterrupted["autoencoder"].metrics["heldout"]


def test_validity_metrics_of_a_perfect_and_an_inverted_world_model():
    valid = np.array([True, True, False, True, False, False, True])
    perfect = M.validity_metrics(valid, valid)
    assert perfect["accuracy"] == 1.0
    assert perfect["invalid_precision"] == perfect["invalid_recall"] == 1.0
    assert perfect["true_invalid"] == 3 and perfect["invalid_share"] == pytest.approx(3 / 7)
    inverted = M.validity_metrics(~valid, valid)
    assert inverted["accuracy"] == 0.0
    assert inverted["invalid_precision"] == inverted["invalid_recall"] == 0.0
    assert inverted["false_invalid"] == 4 and inverted["missed_invalid"] == 3
    everything_valid = M.validity_metrics(np.ones(7, bool), valid)
    assert everything_valid["accuracy"] == pytest.approx(4 / 7)
    assert everything_valid["invalid_recall"] == 0.0
    assert np.isnan(everything_valid["invalid_precision"])  # never predicts "invalid"
    with pytest.raises(ValueError, match="predictions"):
        M.validity_metrics(valid[:3], valid)


def test_sequence_metrics_count_the_eos_and_ignore_what_follows():
    targets = np.array([[11, 12, 0, 0], [13, 0, 0, 0]])
    right = np.array([[11, 12, 2, 0], [13, 2, 0, 0]])
    assert M.sequence_metrics(right, targets) == {"n": 2, "exact_match": 1.0,
                                                  "token_accuracy": 1.0}  # fmt: skip
    after_eos = np.array([[11, 12, 2, 7], [13, 2, 9, 9]])  # garbage after EOS is no error
    assert M.sequence_metrics(after_eos, targets)["exact_match"] == 1.0
    no_eos = np.array([[11, 12, 12, 0], [14, 2, 0, 0]])  # first: no stop; second: wrong word
    out = M.sequence_metrics(no_eos, targets)
    assert out["exact_match"] == 0.0 and out["token_accuracy"] == pytest.approx(3 / 5)


def test_command_width_buckets_and_rejects_too_many_commands():
    widths = (16, 32, 48)
    assert batches.command_width(3, 80, widths) == 16
    assert batches.command_width(17, 80, widths) == 32
    assert batches.command_width(49, 80, widths) == 80
    assert batches.command_width(20, 20, widths) == 20
    with pytest.raises(ValueError, match="max_commands"):
        batches.command_width(81, 80, widths)


def test_recovery_starts_are_the_employees_own_misses_on_train_games(smoke_run):
    """`starts.recovery_starts` on the smoke run's imitation employee: every start is a
    proposal the oracle made on one of the chosen train games (a row of its demonstration
    or the goal) from an inventory that does not hold it, and as many as it reports."""
    from scope_jax.agents.rollout import f_sg
    from scope_jax.pipeline import employee_cem
    from scope_jax.pipeline import starts as St
    from scope_jax.pipeline.setup import agent_params, rollout_models, rollout_width
    from scope_jax.pipeline.trained import stage_inputs
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    run, ctx, inputs = stage_inputs(smoke_run, employee_cem)
    world, tables = default_world(), default_tokenizer().tables
    index, games = St.recovery_games(run.dataset, world, 8, 0)
    models = rollout_models(run.config, rollout_width(run.config, games.commands))
    agent = agent_params(inputs["autoencoder"], inputs["ewm"]["params"], inputs["latents"],
                         employee=inputs["employee"])  # fmt: skip
    config = employee_cem.cem_config(run.budget, inputs)
    found, figures = St.recovery_starts(run.dataset, models, agent, world, tables, config,
                                        run.budget, 8, 0, jax.random.key(0))  # fmt: skip
    assert figures["games"] == 8 and figures["missed"] == int(found.goal.shape[0])
    assert 0 < figures["missed"] <= figures["proposals"]
    assert not np.asarray(jax.vmap(f_sg)(found.counts, found.true)).any()
    true, _, n = St.demonstration_sequences(run.dataset["train"], index, world.n_items)
    goals = np.asarray(games.goal)
    for goal, commands, subgoal in zip(np.asarray(found.goal), np.asarray(found.commands),
                                       np.asarray(found.true), strict=True):  # fmt: skip
        game = [g for g in range(8) if goals[g] == goal
                and (np.asarray(games.commands[g]) == commands).all()]  # fmt: skip
        assert game, "a start of no chosen game"
        rows = [true[g, : n[g]] for g in game]
        goal_row = np.zeros(world.n_items, np.int64)
        goal_row[goal] = 1
        assert any((subgoal == r).all(-1).any() for r in rows) or (subgoal == goal_row).all()
    # Shared into CEM's start table at the share asked for.
    phi0 = St.heldout_employee_starts(run.dataset, world, run.identity["seed"], run.budget)
    table = St.with_recovery(phi0, found, 0.5, 0)
    assert int(table.goal.shape[0]) == 2 * int(phi0.goal.shape[0])


def test_generated_manager_starts_leave_out_every_game_measured(smoke_run, tmp_path):
    """`manager_cem.train_starts` with `starts="generated"`: the stage's seeded draws with
    the held-out splits' instances (and the ADaPT file's, when the budget names one) left
    out, from the empty inventory."""
    from scope_jax.evaluation.reports import instance_keys as keys_of
    from scope_jax.pipeline import manager_cem
    from scope_jax.pipeline.starts import generated_tasks
    from scope_jax.pipeline.trained import stage_inputs
    from scope_jax.world.compiled import default_world

    run, ctx, _ = stage_inputs(smoke_run, manager_cem)
    world = default_world()

    def instance_keys(goal, commands):
        return keys_of(goal, commands, world.max_commands)

    part = dataclasses.replace(run.budget.manager_cem, starts="generated")
    with_generated = dataclasses.replace(run.budget, manager_cem=part)
    starts = manager_cem.train_starts(ctx, world, with_generated)
    assert starts.goal.shape == (part.tasks,) and starts.counts is None
    measured = manager_cem.evaluated_tasks(run.dataset, world, with_generated)
    split_tasks = [run.dataset[s].demos.tasks(world) for s in ("valid", "test")]
    split_keys = [instance_keys(t.goal, t.commands) for t in split_tasks]
    measured_keys = [instance_keys(t.goal, t.commands) for t in measured]
    assert measured_keys == split_keys  # the smoke budget names no ADaPT file
    expected = generated_tasks(world, part.tasks, ctx.seed_for(manager_cem.NAME), measured)
    np.testing.assert_array_equal(np.asarray(starts.commands), np.asarray(expected.commands))
    drawn = set(instance_keys(starts.goal, starts.commands))
    assert not drawn & {k for keys in split_keys for k in keys}

    # A budget that names an ADaPT-format file: its games are left out too.
    from scope_jax.env.tasks import task_commands, task_goal_name
    from scope_jax.world.compiled import default_book

    book, first = default_book(), jax.tree.map(lambda x: x[0], split_tasks[1])
    games = tmp_path / "games.jsonl"
    games.write_text(json.dumps({"goal": task_goal_name(book, first),
                                 "commands": task_commands(book, first)}) + "\n")  # fmt: skip
    evaluation = dataclasses.replace(run.budget.evaluation, adapt_file=str(games))
    with_file = dataclasses.replace(with_generated, evaluation=evaluation)
    measured = manager_cem.evaluated_tasks(run.dataset, world, with_file)
    assert len(measured) == 3
    assert instance_keys(measured[2].goal, measured[2].commands) == split_keys[1][:1]
