"""The EWM against the world on the imitation employee's own actions, at several
acceptance thresholds, for one finished run (nothing is trained).

    python experiments/ewm_agreement.py --run runs/cpu-llm-seed0

The employee stage measures this once, at the threshold the world models roll out with;
runs made before that threshold was calibrated recorded it at logit 0 only. This script
loads the run's autoencoder, EWM and imitation employee and repeats the employee stage's
measurement (`pipeline.employee.employee_milestones`: the employee rolled out in the true
env from held-out Φ0 starts, greedy and sampled, every executed action judged by the EWM)
at logit 0 and at the EWM stage's calibrated threshold (or `--thresholds`).

The target it is read against (the manager-RL issue): accuracy >= 0.97 and at most 2% of
the valid actions rejected, on the sampled employee's actions, against the true env.

Writes `experiments/results/ewm_agreement_<preset>_seed<k>.{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shlex
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
TARGET = {"accuracy_at_least": 0.97, "valid_rejected_at_most": 0.02}


def valid_rejected(m: dict) -> float | None:
    """The share of the valid actions the EWM rejects (`validity_metrics`' counts)."""
    invalid = m["true_invalid"] + m["missed_invalid"]
    valid = m["n"] - invalid
    return m["false_invalid"] / valid if valid else None


def rows_of(milestones: dict, threshold: float, label: str) -> list[dict]:
    rows = []
    for mode in ("greedy", "sampled"):
        entry = milestones.get(f"employee_{mode}")
        if entry is None:
            continue
        m = entry["ewm_vs_true_env"]
        gated = entry["ewm_gated_vs_true_env"]
        rows.append(
            {
                "threshold": threshold,
                "which": label,
                "employee": mode,
                "actions": m["n"],
                "invalid_share": m["invalid_share"],
                "accuracy": m["accuracy"],
                "valid_rejected": valid_rejected(m),
                "invalid_recall": m["invalid_recall"],
                "replay_divergence": entry["ewm_replay_divergence"],
                "subgoal_success_true_env": entry["subgoal_success"],
                "gated_accuracy": gated["accuracy"],
                "gated_valid_rejected": valid_rejected(gated),
                "ewm_vs_true_env": m,
                "ewm_gated_vs_true_env": gated,
                "ewm_vs_strict_env": entry["ewm_vs_strict_env"],
            }
        )
    return rows


def table(rows: list[dict], run: str) -> str:
    lines = [
        f"EWM on the imitation employee's own actions (`{run}`, held-out Φ0 starts, true env)",
        "",
        "| threshold | employee | actions | invalid share | network: accuracy "
        "| network: valid rejected | network: invalid recall | network and rules: accuracy "
        "| network and rules: valid rejected | episodes whose EWM replay diverges |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:

        def share(x):
            return "-" if x is None else f"{x:.3f}"

        lines.append(
            f"| {r['threshold']:.2f} ({r['which']}) | {r['employee']} | {r['actions']} "
            f"| {r['invalid_share']:.3f} | {r['accuracy']:.3f} | {share(r['valid_rejected'])} "
            f"| {r['invalid_recall']:.3f} | {r['gated_accuracy']:.3f} "
            f"| {share(r['gated_valid_rejected'])} | {r['replay_divergence']:.3f} |"
        )
    lines += [
        "",
        f"Target (sampled employee): accuracy >= {TARGET['accuracy_at_least']}, valid "
        f"actions rejected <= {TARGET['valid_rejected_at_most']}. Network: the EWM's "
        "acceptance alone (against the true env). Network and rules: the world model as the "
        "presets roll it out (`ewm_valid_if_applied`): valid when the network accepts and the "
        "strict rules (the recipe among the task's commands) can apply the action. A replay "
        "diverges when the EWM's inventory differs from the true env's before some executed "
        "step or at the end (replayed with the network's acceptance as `valid`).",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        help="acceptance thresholds (EWM logits); default: 0 and the run's calibrated one",
    )
    parser.add_argument("--results", default=RESULTS)
    parser.add_argument("--tag", default="", help="appended to the result files' name "
                        "(ewm_agreement_<preset>_seed<k>_<tag>.*), so that a measurement on "
                        "another run of the same seed does not write over an earlier "
                        "one")  # fmt: skip
    args = parser.parse_args(argv)
    from scope_jax.data.storage import load_dataset
    from scope_jax.pipeline.employee import employee_milestones
    from scope_jax.pipeline.run import read_run, run_budget
    from scope_jax.pipeline.setup import pipeline_config
    from scope_jax.pipeline.stages import run_stages
    from scope_jax.presets import get_preset
    from scope_jax.provenance import provenance

    made_by = provenance()
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    began = time.perf_counter()
    run = read_run(args.run)
    if run is None or not os.path.exists(os.path.join(args.run, "employee", "result.json")):
        parser.error(f"{args.run} holds no run with a finished employee stage")
    budget = run_budget(run["preset"], run["subgoals"])
    config = pipeline_config(get_preset(run["preset"]).models)
    dataset = load_dataset(os.path.join(args.run, "data"))
    # Loads the finished stages; a stage trained with other options is an error, not a rerun.
    out = run_stages(config, dataset, args.run, run["seed"], budget, ("employee",), progress=False)
    ewm = out["ewm"].outputs
    calibrated = float(ewm["threshold"])
    thresholds = args.thresholds or sorted({0.0, calibrated}, reverse=True)
    # The milestones roll the employee out in the decodings its budget names; a preset
    # that names none (the quick preset skips them during training) would leave the table
    # empty, so this measurement asks for both whatever the run's stage did.
    measured = dataclasses.replace(
        budget, employee=dataclasses.replace(budget.employee, rollout_modes=("greedy", "sampled"))
    )
    rows = []
    for threshold in thresholds:
        milestones = employee_milestones(
            config,
            dataset,
            out["employee"].outputs,
            out["autoencoder"].outputs,
            ewm["params"],
            out["latents"].outputs["command_latents"],
            measured,
            run["seed"],
            ewm_threshold=threshold,
        )
        label = "calibrated" if threshold == calibrated else "given"
        rows += rows_of(milestones, threshold, label)
        print(table(rows, args.run), flush=True)
    if not rows:
        raise SystemExit(f"{args.run}: the employee milestones measured no actions")
    sampled = [r for r in rows if r["employee"] == "sampled" and r["which"] == "calibrated"]
    met = {}
    for prefix in ("", "gated_"):
        if sampled:
            r = sampled[0]
            rejected = r[f"{prefix}valid_rejected"]
            met[prefix.rstrip("_") or "network"] = bool(
                r[f"{prefix}accuracy"] >= TARGET["accuracy_at_least"]
                and rejected is not None
                and rejected <= TARGET["valid_rejected_at_most"]
            )
    command = "python experiments/ewm_agreement.py " + " ".join(
        map(shlex.quote, argv if argv is not None else sys.argv[1:])
    )
    data = {
        "command": command,
        "started": started,
        "run": run,
        "calibrated_threshold": calibrated,
        "rows": rows,
        "target": TARGET | {"met_at_calibrated_threshold": met},
        "provenance": made_by,
        "wall_s": time.perf_counter() - began,
    }
    os.makedirs(args.results, exist_ok=True)
    stem = os.path.join(args.results, f"ewm_agreement_{run['preset']}_seed{run['seed']}")
    stem += f"_{args.tag}" if args.tag else ""
    with open(stem + ".json", "w") as fp:
        json.dump(data, fp, indent=2, sort_keys=True)
        fp.write("\n")
    with open(stem + ".md", "w") as fp:
        fp.write(
            f"Command: `{command}` (started {started}; commit {made_by.get('commit')}, dirty "
            f"{made_by.get('dirty')}; {data['wall_s'] / 60:.1f} min)\n\n{table(rows, args.run)}\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
