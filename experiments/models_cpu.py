"""Issue #4's targets on real data: the pipeline's first stages at the `cpu` model preset.

    python experiments/models_cpu.py [--data runs/data/quick] [--out runs/models_cpu]
                                     [--seed 0] [--budget cpu]

Builds the dataset (the `quick` data preset: 20K train trajectories) if `--data` holds
none, runs `scope_jax.pipeline.stages` (autoencoder, latent cache, EWM, employee
imitation; finished stages are skipped, interrupted ones resume), and writes the measured
figures beside their targets, with the command, seed, wall time per stage and load
averages, to experiments/results/models_cpu.{json,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")

TARGETS = {
    "autoencoder held-out exact match": (0.99, ("autoencoder", "heldout", "exact_match")),
    "EWM accuracy, held-out recorded transitions": (
        0.99,
        ("ewm", "heldout_recorded", "accuracy"),
    ),
    "EWM accuracy on the employee's sampled actions (strict env)": (
        0.97,
        ("employee", "employee_sampled", "ewm_vs_strict_env", "accuracy"),
    ),
}


def _dig(tree, path):
    for key in path:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def _dataset(path: str, data_preset: str, seed: int):
    from scope_jax.data.build import PRESETS, build_dataset
    from scope_jax.data.storage import load_dataset, read_manifest, save_dataset
    from scope_jax.data.subgoals import DECOMPOSITIONS

    if not os.path.exists(os.path.join(path, "manifest.json")):
        preset = PRESETS[data_preset]
        started = time.perf_counter()
        dataset = build_dataset(
            preset.config, seed, preset.n_train, preset.n_valid, preset.n_test,
            list(DECOMPOSITIONS), preset=data_preset,
        )  # fmt: skip
        save_dataset(dataset, path)
        print(f"dataset built in {time.perf_counter() - started:.1f} s: {path}", flush=True)
    read_manifest(path)
    return load_dataset(path)


def _markdown(report: dict) -> str:
    lines = [
        "# Models at the cpu preset on real data (issue #4)",
        "",
        f"Command: `{report['command']}`  ",
        f"Seed {report['seed']}; model preset `{report['preset']}` (autoencoder max_len "
        f"{report['config']['autoencoder']['max_len']}); budget `{report['budget_name']}`; "
        f"dataset `{report['dataset']['preset']}` ({report['dataset']['sizes']}).  ",
        f"Machine: {report['machine']}; started {report['started']}; total wall "
        f"{report['total_s'] / 60:.1f} min.",
        "",
        "## Targets",
        "",
        "| figure | target | measured | met |",
        "|---|---|---|---|",
    ]
    for name, row in report["targets"].items():
        value = row["measured"]
        shown = "—" if value is None else f"{value:.4f}"
        lines.append(f"| {name} | >= {row['target']} | {shown} | {'yes' if row['met'] else 'NO'} |")
    lines += ["", "## Stages", "", "| stage | wall s | skipped | load average (1, 5, 15 min) |",
              "|---|---|---|---|"]  # fmt: skip
    for name, stage in report["stages"].items():
        load = ", ".join(f"{x:.2f}" for x in stage["load_average"])
        lines.append(f"| {name} | {stage['wall_s']:.1f} | {stage['skipped']} | {load} |")
    m = {k: v["metrics"] for k, v in report["stages"].items()}
    ae, ewm, emp = m.get("autoencoder", {}), m.get("ewm", {}), m.get("employee", {})
    lines += ["", "## Figures", ""]
    if ae:
        lines.append(
            f"- Autoencoder: corpus {ae['corpus']['distinct_texts']} distinct texts "
            f"({ae['corpus']['heldout']} held out); lengths max {ae['corpus']['lengths']['max']}, "
            f"p99 {ae['corpus']['lengths']['p99']:.0f}, cut by max_len "
            f"{ae['corpus']['lengths']['cut_share']:.4%}; {ae['epochs']} epochs "
            f"({ae['examples_seen']} examples, {ae['train_examples_per_s']:.0f} ex/s). Held-out "
            f"greedy exact match {ae['heldout']['exact_match']:.4f}, token accuracy "
            f"{ae['heldout']['token_accuracy']:.4f}; by kind: "
            + ", ".join(
                f"{k} {v['exact_match']:.3f} (n={v['n']})" for k, v in ae["heldout_by_kind"].items()
            )  # fmt: skip
        )
    if "latents" in m:
        lat = m["latents"]
        lines.append(
            f"- Latent cache: {lat['distinct_texts']} distinct texts encoded "
            f"({lat['encode_texts_per_s']:.0f} texts/s); max length "
            f"{lat['text_lengths']['max']} tokens (cut share "
            f"{lat['text_lengths']['cut_share']:.4%}); "
            + "; ".join(
                f"{s}: {v['rows']} Φ rows, recorded invalid {v['recorded_invalid_share']:.3f},"
                f" random-action invalid {v['random_invalid_share']:.3f}, strict label"
                f" != recorded {v['strict_label_differs_from_recorded']}"
                for s, v in lat["splits"].items()
            )  # fmt: skip
        )
    if ewm:
        r, q = ewm["heldout_recorded"], ewm["heldout_random"]
        lines.append(
            f"- EWM: {ewm['train_examples']} train examples (invalid share "
            f"{ewm['train_invalid_share']:.3f}), {ewm['epochs']} epoch(s), "
            f"{ewm['train_examples_per_s']:.0f} ex/s. Held-out recorded: accuracy "
            f"{r['accuracy']:.4f}, invalid precision {r['invalid_precision']:.3f} / recall "
            f"{r['invalid_recall']:.3f} (n={r['n']}, invalid {r['invalid_share']:.3f}); "
            f"held-out random actions: accuracy {q['accuracy']:.4f}, invalid precision "
            f"{q['invalid_precision']:.3f} / recall {q['invalid_recall']:.3f}."
        )
    if emp:
        h = emp["heldout_phi"]
        lines.append(
            f"- Employee BC: {emp['train_examples']} train Φ rows, {emp['epochs']} epoch(s), "
            f"{emp['train_examples_per_s']:.0f} ex/s. Held-out Φ: token accuracy "
            f"{h['token_accuracy']:.4f}, greedy exact match {h['exact_match']:.4f}, NLL "
            f"{h['nll']:.3f}."
        )
        for mode in ("greedy", "sampled"):
            if f"employee_{mode}" not in emp:
                continue
            e = emp[f"employee_{mode}"]
            lines.append(
                f"  - {mode}, {emp['phi0_starts']} held-out Φ0 starts in the true env: "
                f"subgoal success {e['subgoal_success']:.4f} (already held at the start "
                f"{e['already_reached_at_start']:.3f}), env steps {e['env_steps_mean']:.2f}, "
                f"invalid rate {e['invalid_rate']:.3f}; EWM on its executed actions: accuracy "
                f"{e['ewm_vs_strict_env']['accuracy']:.4f} vs the strict env, "
                f"{e['ewm_vs_true_env']['accuracy']:.4f} vs the true env (n="
                f"{e['ewm_vs_strict_env']['n']}); EWM replay diverges in "
                f"{e['ewm_replay_divergence']:.3f} of episodes."
            )
    lines += ["", "Full numbers: `models_cpu.json`.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default="runs/data/quick")
    parser.add_argument("--data-preset", default="quick")
    parser.add_argument("--out", default="runs/models_cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--budget", default="cpu")
    parser.add_argument("--results", default=RESULTS)
    args = parser.parse_args(argv)

    import jax

    from scope_jax.models.config import config_to_dict
    from scope_jax.pipeline import stages as S

    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    load_start = list(os.getloadavg())
    dataset = _dataset(args.data, args.data_preset, args.seed)
    data_s = time.perf_counter() - t0
    config = S.pipeline_config(args.preset)
    budget = S.BUDGETS[args.budget]
    stages = {}
    functions = {"autoencoder": S.train_autoencoder, "latents": S.cache_latents,
                 "ewm": S.train_ewm, "employee": S.train_employee}  # fmt: skip
    for name in S.STAGES:
        began = time.perf_counter()
        result = functions[name](config, dataset, args.out, args.seed, budget)
        stages[name] = {
            "wall_s": time.perf_counter() - began,
            "recorded_wall_s": result.wall_s,
            "skipped": result.skipped,
            "load_average": list(os.getloadavg()),
            "metrics": result.metrics,
        }
        print(f"{name}: {stages[name]['wall_s']:.1f} s (skipped {result.skipped})", flush=True)
    report = {
        "command": "python " + " ".join([os.path.relpath(__file__)] + sys.argv[1:]),
        "seed": args.seed,
        "preset": args.preset,
        "budget_name": args.budget,
        "budget": dataclasses.asdict(budget),
        "config": config_to_dict(config),
        "dataset": {
            "path": args.data,
            "preset": dataset.manifest.get("preset"),
            "sizes": dataset.manifest["sizes"],
            "data_s": data_s,
        },  # fmt: skip
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}",
        "started": started,
        "load_average_start": load_start,
        "load_average_end": list(os.getloadavg()),
        "total_s": time.perf_counter() - t0,
        "stages": stages,
    }
    report["targets"] = {}
    metrics = {k: v["metrics"] for k, v in stages.items()}
    for name, (target, path) in TARGETS.items():
        value = _dig(metrics, path)
        report["targets"][name] = {"target": target, "measured": value,
                                   "met": value is not None and value >= target}  # fmt: skip
    os.makedirs(args.results, exist_ok=True)
    with open(os.path.join(args.results, "models_cpu.json"), "w") as fp:
        json.dump(report, fp, indent=2, sort_keys=True, default=str)
        fp.write("\n")
    with open(os.path.join(args.results, "models_cpu.md"), "w") as fp:
        fp.write(_markdown(report))
    print(_markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
