"""The command line as a user drives it."""

import json
import subprocess
import sys

import pytest

from scope_jax.cli import main


def _run(args, stdin=""):
    return subprocess.run(
        [sys.executable, "-m", "scope_jax.cli", *args],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_help_lists_the_subcommands():
    out = _run(["--help"])
    assert out.returncode == 0
    assert "play" in out.stdout and "plan" in out.stdout


def test_play_from_stdin_crafts_the_goal():
    task = {
        "goal": "stick",
        "commands": ["craft 4 stick using 2 planks", "craft 4 oak planks using 1 oak logs"],
    }
    actions = (
        "get 1 oak logs\ncraft 4 oak planks using 1 oak logs\nfoo bar\n"
        "craft 4 stick using 2 oak planks\n"
    )
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".jsonl", delete=False) as fp:
        fp.write(json.dumps(task) + "\n")
    out = _run(["play", "--tasks", fp.name, "--line", "1"], actions)
    assert out.returncode == 0, out.stderr
    assert "Got 1 oak logs" in out.stdout
    assert "Could not execute foo bar" in out.stdout
    assert "Crafted 4 minecraft:stick" in out.stdout and "Goal crafted in 4 steps" in out.stdout


def test_play_names_a_missing_task_line(tmp_path):
    path = tmp_path / "t.jsonl"
    path.write_text('{"goal": "stick", "commands": ["craft 1 moon"]}\n')
    out = _run(["play", "--tasks", str(path), "--line", "1"])
    assert out.returncode == 2
    assert "unknown command 'craft 1 moon'" in out.stderr
    assert "no loadable task on line 1" in out.stderr


def test_plan_solves_a_task_file_and_writes_json(tmp_path, capsys):
    path = tmp_path / "games.jsonl"
    lines = [
        {
            "goal": "stick",
            "commands": ["craft 4 stick using 2 planks", "craft 4 oak planks using 1 oak logs"],
        },
        {"goal": "oak planks", "commands": ["craft 4 oak planks using 1 oak logs"]},
    ]
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\nnot json\n")
    assert main(["plan", "--tasks", str(path), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr()
    row = next(line for line in printed.out.splitlines() if line.startswith("planner success"))
    assert row.split("|")[1].strip() == "1.000"
    assert "games.jsonl:3: not JSON" in printed.err
    result = json.loads((tmp_path / "out" / "planner_results.json").read_text())
    assert [g["actions"] for g in result["games"]] == [3, 2]


def test_plan_reports_a_missing_file(capsys):
    assert main(["plan", "--tasks", "/nonexistent.jsonl"]) == 2
    assert "task file not found" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [["play", "--seed", "-3"], ["plan", "--max-steps", "x"]])
def test_bad_arguments_are_named(bad):
    out = _run(bad)
    assert out.returncode == 2 and ("--seed" in out.stderr or "--max-steps" in out.stderr)


def test_params_reports_the_paper_preset_near_11_04_million(capsys):
    assert main(["params", "--preset", "paper", "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)
    assert counts["vocab_size"] == 583
    assert abs(counts["total"] / 11.04e6 - 1) < 0.10
    assert main(["params", "--preset", "quick"]) == 0
    assert "total" in capsys.readouterr().out
    # A run preset's count is of the models it runs: the quick preset runs the cpu widths.
    totals = {}
    for name in ("quick", "cpu", "smoke"):
        assert main(["params", "--preset", name, "--json"]) == 0
        totals[name] = json.loads(capsys.readouterr().out)["total"]
    assert totals["quick"] == totals["cpu"] != totals["smoke"]


def test_run_names_too_many_devices_before_doing_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--preset", "smoke", "--out", str(out), "--devices", "64"]) == 2
    assert "--devices 64: this process sees 1 device(s)" in capsys.readouterr().err
    assert not out.exists()


def test_run_reports_a_users_error_but_lets_a_bug_keep_its_traceback(tmp_path, capsys,
                                                                   monkeypatch):  # fmt: skip
    from scope_jax.errors import ConfigError
    from scope_jax.pipeline import run

    def fails(error):
        def run_pipeline(*args, **kwargs):
            raise error

        return run_pipeline

    argv = ["run", "--preset", "smoke", "--out", str(tmp_path / "run"), "--quiet"]
    monkeypatch.setattr(run, "run_pipeline", fails(ConfigError("bad --thing 3")))
    assert main(argv) == 2
    assert "error: bad --thing 3" in capsys.readouterr().err
    # a ValueError that is no ConfigError is a bug: it propagates, traceback and all
    monkeypatch.setattr(run, "run_pipeline", fails(ValueError("shapes (3,) and (4,)")))
    with pytest.raises(ValueError, match="shapes"):
        main(argv)


def test_run_help_lists_devices_and_the_multi_host_entry(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    for option in ("--devices", "--coordinator", "--num-processes", "--process-id"):
        assert option in text
