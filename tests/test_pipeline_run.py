"""The main job end to end at the `smoke` run preset: every stage through the CLI, the
results table and files, skipping, determinism of results.json, `--resume`, and the
`eval` / `trace` commands on a finished run."""

import json
import os
import shutil

import pytest

from scope_jax.cli import main
from scope_jax.pipeline import run as R
from scope_jax.pipeline import stages as S
from scope_jax.pipeline.graph import RESULT


@pytest.fixture(scope="module")
def finished(smoke_run):
    return smoke_run  # one smoke run per session, shared with tests/test_bad_input.py


def _read(path):
    with open(path, "rb") as fp:
        return fp.read()


def test_every_stage_finishes_and_the_run_writes_its_results(finished, capsys):
    for stage in S.STAGES:
        with open(os.path.join(finished, stage, RESULT)) as fp:
            assert json.load(fp)["identity"]["stage"] == stage
    results = json.loads(_read(os.path.join(finished, R.RESULTS_FILE)))
    assert set(results["stages"]) == set(S.STAGES)
    evaluation = results["stages"]["evaluation"]["sets"]["test"]
    assert evaluation["games"] == 8 and 0.0 <= evaluation["success"] <= 1.0
    # Text replays of the JAX rollouts end the same in our text env and the reference.
    assert evaluation["text_replay"]["same_outcome"], evaluation["text_replay"]
    with open(os.path.join(finished, "evaluation", "test_games.jsonl")) as fp:
        rows = [json.loads(line) for line in fp]
    assert len(rows) == 8 and {"goal", "success", "subgoals", "env_steps"} <= set(rows[0])
    # No timing leaks into results.json (those go to timings.json).
    text = _read(os.path.join(finished, R.RESULTS_FILE)).decode()
    assert "seconds" not in text and "elapsed" not in text
    table = _read(os.path.join(finished, R.TABLE_FILE)).decode()
    # The table's row holds this run's measured success (beside the paper's 0.56).
    row = next(line for line in table.splitlines() if "ultimate success, generated test" in line)
    assert f"| {evaluation['success']:.3f} | 0.56" in row, row
    before = results["stages"]["employee_cem"]["heldout_true_env_before"]
    assert 0.0 <= before["subgoal_success"] <= 1.0
    manager = results["stages"]["manager_cem"]["heldout_true_env_before"]
    assert 0.0 <= manager["mwm_success"] <= 1.0
    assert manager["mwm_minus_true_env"] == manager["mwm_success"] - manager["success"]
    # Per-game outcomes, for paired comparisons on the same games: one digit a game.
    for solved, rate in ((manager["solved"], manager["success"]),
                         (manager["mwm_solved"], manager["mwm_success"])):  # fmt: skip
        assert len(solved) == manager["games"] and set(solved) <= {"0", "1"}
        assert solved.count("1") / manager["games"] == rate
    # Beside every set: the random agent at the same budget, and the split by plan length.
    assert 0.0 <= evaluation["random_agent"]["success"] <= 1.0
    by_length = evaluation["report"]["success_by_plan_length"]
    assert sum(cell["games"] for cell in by_length.values()) == 8
    # Every env step is an attempt; a decision is one attempt or two (one retry).
    invalid = evaluation["report"]["invalid"]
    assert invalid["attempts"] == round(evaluation["mean_env_steps"] * 8)
    assert invalid["decisions"] <= invalid["attempts"] <= 2 * invalid["decisions"]
    assert invalid["invalid_decisions"] <= invalid["invalid_attempts"] <= invalid["attempts"]
    # (The smoke agent may make no attempt at all: its untrained manager's proposals parse
    # to nothing; the rate is then None, not a division by zero.)
    per_attempt = invalid["invalid_attempts"] / invalid["attempts"] if invalid["attempts"] else None
    assert invalid["invalid_per_attempt"] == per_attempt
    # Games split by whether training shows their goal, for ours and the random agent.
    for coverage, rate in ((evaluation["report"]["goal_coverage"], evaluation["success"]),
                           (evaluation["random_agent"]["goal_coverage"],
                            evaluation["random_agent"]["success"])):  # fmt: skip
        parts = (coverage["seen"], coverage["unseen"])
        assert sum(p["games"] for p in parts) == 8 and 1 <= coverage["instances"] <= 8
        solved = sum(p["success"] * p["games"] for p in parts if p["games"])
        assert abs(solved - rate * 8) < 1e-9
    assert "task instance counted once, test split" in table
    # What made the run: the preset in full and the code's version.
    assert results["preset"]["name"] == "smoke" and results["preset"]["budget"]["sampled_retry"]
    assert set(results["provenance"]) >= {"commit", "dirty", "packages", "python", "cpu"}
    assert isinstance(results["provenance"]["cpu"], str) and results["provenance"]["cpu"]
    # The cores the run may use change its low bits: recorded, as the affinity says.
    assert results["provenance"]["cores_usable"] == len(os.sched_getaffinity(0))


def test_rerun_skips_every_stage_and_gives_the_same_results(finished):
    first = _read(os.path.join(finished, R.RESULTS_FILE))
    again = R.run_pipeline("smoke", finished, 0, progress=False)
    assert set(again["timings"]["skipped"]) == set(S.STAGES)
    assert _read(os.path.join(finished, R.RESULTS_FILE)) == first


def test_same_seed_same_results_json_bit_for_bit(finished, second_smoke_run):
    """A second run from scratch (the data too), in another process, writes the same
    results.json."""
    again = _read(os.path.join(second_smoke_run, R.RESULTS_FILE))
    assert again == _read(os.path.join(finished, R.RESULTS_FILE))


def test_an_interrupted_stage_needs_resume(finished, tmp_path, capsys):
    out = str(tmp_path / "copy")
    shutil.copytree(finished, out)
    # manager_cem as if killed after its last checkpoint: checkpoints, no result.
    os.remove(os.path.join(out, "manager_cem", RESULT))
    os.remove(os.path.join(out, "evaluation", RESULT))
    assert main(["run", "--preset", "smoke", "--out", out, "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["run", "--preset", "smoke", "--out", out, "--quiet", "--resume"]) == 0
    assert _read(os.path.join(out, R.RESULTS_FILE)) == _read(os.path.join(finished, R.RESULTS_FILE))


def test_another_preset_in_the_same_folder_is_refused(finished, capsys):
    assert main(["run", "--preset", "quick", "--out", finished, "--quiet"]) == 2
    assert "preset" in capsys.readouterr().err


def test_a_run_loads_with_the_budget_its_stages_were_made_with(finished):
    """`trained.load_run(folder, budget)`: the stages are checked against the budget given
    (a manager_rl.py variant folder's manager_cem ran with other options), so the preset's
    own budget loads the run and one whose manager CEM differs is refused, naming it."""
    import dataclasses

    from scope_jax.pipeline.graph import StageMismatchError
    from scope_jax.pipeline.trained import load_run

    run = load_run(finished)
    assert load_run(finished, run.budget).budget == run.budget
    part = run.budget.manager_cem
    faster = dataclasses.replace(part.cem, learning_rate=part.cem.learning_rate * 10)
    other = dataclasses.replace(run.budget, manager_cem=dataclasses.replace(part, cem=faster))
    with pytest.raises(StageMismatchError, match="manager_cem"):
        load_run(finished, other)


def test_eval_on_a_task_file_with_a_bad_line(finished, adapt_path, tmp_path, capsys):
    with open(adapt_path) as fp:
        lines = fp.read().splitlines()[:3]
    bad = json.dumps({"goal": "golden unicorn", "commands": []})
    wide = json.dumps({"goal": "stick", "commands": ["craft 4 stick using 2 planks"] * 99})
    tasks = tmp_path / "tasks.jsonl"
    tasks.write_text("\n".join(lines + [bad, "not json", wide]) + "\n")
    out = str(tmp_path / "eval")
    assert main(["eval", "--checkpoint", finished, "--tasks", str(tasks), "--out", out]) == 0
    captured = capsys.readouterr()
    assert "golden unicorn" in captured.err and "tasks.jsonl:5: not JSON" in captured.err
    assert "tasks.jsonl:6: 99 commands, more than the task width" in captured.err
    with open(os.path.join(out, "tasks_games.jsonl")) as fp:
        rows = [json.loads(line) for line in fp]
    assert len(rows) == 3 and all("adapt_gpt35_success" in r for r in rows)
    assert "3 games" in captured.out


def test_eval_on_a_file_that_is_not_text_is_an_error_not_a_traceback(finished, tmp_path,
                                                                     capsys):  # fmt: skip
    tasks = tmp_path / "tasks.jsonl"
    tasks.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff")
    assert main(["eval", "--checkpoint", finished, "--tasks", str(tasks)]) == 2
    assert "tasks.jsonl: not UTF-8 text" in capsys.readouterr().err


def test_eval_refuses_an_unfinished_run(tmp_path, capsys):
    assert main(["eval", "--checkpoint", str(tmp_path), "--tasks", __file__]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_trace_prints_the_game_as_the_appendix(finished, capsys):
    assert main(["trace", "--checkpoint", finished, "--game", "1"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("Final goal: ") and "Available commands:" in text
    assert "Policy inference:" in text and "Outcome: goal" in text
    assert main(["trace", "--checkpoint", finished, "--game", "99"]) == 2


def test_trace_on_a_task_file_warns_of_dropped_lines_and_names_the_line_shown(
        finished, adapt_path, tmp_path, capsys):  # fmt: skip
    """A dropped line shifts the game numbers: the trace says which file line it shows."""
    with open(adapt_path) as fp:
        good = fp.read().splitlines()[:2]
    tasks = tmp_path / "tasks.jsonl"
    tasks.write_text("\n".join([json.dumps({"goal": "golden unicorn", "commands": []}),
                                *good]) + "\n")  # fmt: skip
    assert main(["trace", "--checkpoint", finished, "--tasks", str(tasks), "--game", "0"]) == 0
    captured = capsys.readouterr()
    assert "warning: " in captured.err and "golden unicorn" in captured.err
    assert captured.out.startswith(f"game 0: line 2 of {tasks}\nFinal goal: ")


def test_the_results_table_gives_the_ewm_at_the_threshold_the_world_models_use():
    def stages(ewm):
        return {"stages": {"ewm": ewm}, "run": {"preset": "quick", "seed": 0, "subgoals": "llm"}}

    raw = {"heldout_recorded": {"accuracy": 0.143, "invalid_recall": 0.987}}
    calibrated = raw | {"calibrated": {"heldout_recorded": {"accuracy": 0.925,
                                                            "invalid_recall": 0.0}}}  # fmt: skip
    line = "EWM at its calibrated threshold"
    table = R.results_table(stages(calibrated))
    assert "| EWM accuracy, held-out recorded transitions | 0.143 | - |" in table
    assert [x for x in table.splitlines() if line in x][0].endswith("| 0.925 / 0.000 | - |")
    assert line not in R.results_table(stages(raw))  # no calibration: no such line
