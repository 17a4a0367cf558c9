"""Smoke run of benchmarks/env_throughput.py at tiny sizes: the script runs end to end
and writes every field the results file promises. No timing is asserted."""

import json
import math
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def env_throughput():
    sys.path.insert(0, ROOT)
    try:
        from benchmarks import env_throughput
    finally:
        sys.path.remove(ROOT)
    return env_throughput


def test_help_lists_the_options(env_throughput, capsys):
    with pytest.raises(SystemExit) as exit_info:
        env_throughput.parse_args(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--batch-sizes", "--steps", "--repeats", "--output", "--quick"):
        assert option in text


def test_bad_sizes_are_rejected_by_name(env_throughput, capsys):
    with pytest.raises(SystemExit):
        env_throughput.parse_args(["--steps", "0"])
    assert "--steps" in capsys.readouterr().err


def test_quick_run_writes_the_results(env_throughput, tmp_path):
    out = tmp_path / "env_throughput.json"
    returned = env_throughput.main(["--quick", "--output", str(out)])
    result = json.loads(out.read_text())
    assert result == json.loads(json.dumps(returned))

    for key in (
        "reference_steps_per_s",
        "jax_steps_per_s",
        "step_ratio_best",
        "token_step_ratio_best",
        "reset_ratio",
        "machine",
        "command",
        "date",
        "wall_time_s",
        "memory",
    ):
        assert key in result, key
    for key in ("platform", "cpu_model", "cores", "jax_version", "device"):
        assert result["machine"][key], key
    batches = {str(b) for b in env_throughput.parse_args(["--quick"]).batch_sizes}
    for form in ("structured", "tokens", "structured_baseline", "tokens_baseline"):
        assert set(result["jax_steps_per_s"][form]) == batches
        for rate in result["jax_steps_per_s"][form].values():
            assert rate > 0 and math.isfinite(rate)
        for row in result["jax_steps"][form].values():
            assert row["compile_s"] > 0
    assert result["memory"]["bandwidth_bound_steps_per_s"] > 0
    assert result["memory"]["sparse_bandwidth_bound_steps_per_s"] > 0
    assert result["memory"]["state_bytes"]["fields"]["counts"] == 4 * 676
    assert result["reference"]["reset"]["goals"] == 2
    assert {r["sampler"] for r in result["jax_resets"]} == {
        "sample_task",
        "baseline_sample_task",
    }
    # The current and baseline steps, structured and from tokens, stepped the same
    # streams to the same final states and outcomes, and the sampler's tasks are valid.
    assert result["consistent_outcomes_across_forms"] is True
