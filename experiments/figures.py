"""The paper's Figs. 4-6 as PNGs, from the runs' logged metrics (CPU runs: every figure
says so in its title).

    python experiments/figures.py --preset cpu --seeds 0

  fig4_manager_rl_<preset>.png     manager success during its CEM: the MWM success of each
                                   iteration (what the rollouts saw), the held-out success
                                   in the true env at each kept checkpoint (per seed) and
                                   before and after (over the seeds), per variant; the
                                   paper's final figure as a point
  fig5_subgoal_vs_ultimate_<preset>.png
                                   subgoal success (held-out Φ0 starts) against ultimate
                                   success (held-out games, the run's final manager) for
                                   each kept employee checkpoint: imitation (iteration 0)
                                   and the CEM checkpoints still on disk
  fig6_subgoal_quality_<preset>.png
                                   (a) LLM subgoals with and without quantities, (b) the
                                   remapped-names variants against p, with the paper's points
Fig. 4's checkpoint points and Fig. 5's points are computed once per run, while its
checkpoints are on disk, and cached in the run folder (`fig4_points.json`,
`fig5_points.json`: `experiments/archive_runs.py` keeps them); the rest is read from files
the runs wrote.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

FIG4_FILE = "fig4_points.json"
FIG5_FILE = "fig5_points.json"
PAPER_FINAL = {"llm": 0.56, "hand": 0.58, "flat": 0.28}
PAPER_REMAP = {0.25: (0.29, 0.09), 1.0: (0.05, 0.02)}  # p: (subgoal, ultimate)


def _records(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as fp:
        return [json.loads(line) for line in fp if line.strip()]


def _result(folder: str, stage: str) -> dict | None:
    path = os.path.join(folder, stage, "result.json")
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        return json.load(fp)["metrics"]


def _has_checkpoints(folder: str, stage: str) -> bool:
    """Whether the run still holds `stage`'s checkpoints (an archive of it does not)."""
    from scope_jax.training.loops import CHECKPOINT_DIR

    directory = os.path.join(folder, stage, CHECKPOINT_DIR)
    return os.path.isdir(directory) and bool(os.listdir(directory))


def employee_checkpoint_points(folder: str) -> list[dict] | None:
    """[{iteration, subgoal_success, success}] for the imitation employee and each kept
    employee-CEM checkpoint, measured as the stages measure (same starts, games, keys).
    Cached in the run folder; None without the cache where the checkpoints are gone (a run
    archived by `archive_runs.py` without its points)."""
    cache = os.path.join(folder, FIG5_FILE)
    if os.path.exists(cache):
        with open(cache) as fp:
            return json.load(fp)
    if not _has_checkpoints(folder, "employee_cem"):
        return None

    from scope_jax import keys
    from scope_jax.agents import cem
    from scope_jax.pipeline import starts as St
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.pipeline.trained import load_run, stage_outputs
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.training.checkpoint import checkpoint_steps, restore_checkpoint
    from scope_jax.training.loops import CHECKPOINT_DIR
    from scope_jax.world.compiled import default_world

    run = load_run(folder)
    world, tokenizer = default_world(), default_tokenizer()
    b, seed = run.budget, run.identity["seed"]
    imitation = stage_outputs(run, "employee")
    starts = St.heldout_employee_starts(run.dataset, world, seed, b)
    games = St.heldout_games(run.dataset, world, seed, b)
    models = rollout_models(run.config, rollout_width(run.config, starts.commands,
                                                      games.commands))  # fmt: skip
    init, _ = cem.make_iteration(models, world, tokenizer.tables, b.employee_cem.cem, "employee")
    start_state = init(imitation)
    employees = {0: imitation}
    directory = os.path.join(folder, "employee_cem", CHECKPOINT_DIR)
    for step in checkpoint_steps(directory):
        state, _ = restore_checkpoint(directory, start_state, config=run.config.employee,
                                      vocabulary=tokenizer.vocab, step=step)  # fmt: skip
        employees[int(step)] = state.ema
    key_employee = keys.key_for(seed, "employee_cem", keys.MEASURE)
    key_games = keys.key_for(seed, "manager_cem", keys.MEASURE)
    points = []
    for iteration, params in sorted(employees.items()):
        agent = run.agent.replace(employee=params)
        sub = St.employee_subgoal_success(
            models, agent, tokenizer.tables, world, starts, key_employee, b.rollout_steps,
            b.sampled_retry,
        )  # fmt: skip
        ult = St.hierarchical_success(models, agent, world, tokenizer.tables, games, key_games, b)
        points.append({"iteration": iteration, "subgoal_success": sub["subgoal_success"],
                       "success": ult["success"],
                       "hierarchical_subgoal_success": ult["subgoal_success"]})  # fmt: skip
    with open(cache, "w") as fp:
        json.dump(points, fp, indent=2)
    return points


def manager_checkpoint_points(folder: str, compute: bool = True) -> list[dict] | None:
    """[{iteration, success, mwm_success, ...}] of the imitation manager (iteration 0) and of
    each kept manager-CEM checkpoint, on the stage's held-out games in the true env and the
    MWM, as the stage measures before and after (`manager_cem.checkpoint_success`).
    Cached in the run folder (`fig4_points.json`); None without the cache where `compute`
    is off or the checkpoints are gone (a run archived without its points). Raises
    RuntimeError when iteration 0 or the last iteration differs from the stage's own before
    and after (the points would then not be the stage's measure)."""
    cache = os.path.join(folder, FIG4_FILE)
    if os.path.exists(cache):
        with open(cache) as fp:
            return json.load(fp)
    if not compute or not _has_checkpoints(folder, "manager_cem"):
        return None
    from scope_jax.pipeline import manager_cem
    from scope_jax.pipeline.trained import stage_inputs

    run, ctx, inputs = stage_inputs(folder, manager_cem)
    points = manager_cem.checkpoint_success(ctx, inputs, run.budget)
    stage = _result(folder, manager_cem.NAME)
    for point, measured in ((points[0], "heldout_true_env_before"),
                            (points[-1], "heldout_true_env_after")):  # fmt: skip
        if point["success"] != stage[measured]["success"]:
            raise RuntimeError(f"{folder}: the manager at iteration {point['iteration']} scores "
                               f"{point['success']}, the stage's {measured} "
                               f"{stage[measured]['success']}")  # fmt: skip
    with open(cache, "w") as fp:
        json.dump(points, fp, indent=2)
    return points


def _title(ax, text: str, preset: str):
    ax.set_title(f"{text}\n({preset} preset, CPU run)", fontsize=10)


def mean_std(groups) -> tuple[list[float], list[float | None]]:
    """The mean and sample std (ddof=1, as Table 1's) of each group of values; the std is
    None for a group of one value."""
    cells = [common.spread(g) for g in groups]
    return [c["mean"] for c in cells], [c["std"] for c in cells]


def fig4(root: str, preset: str, seeds, variants, plt, results: str = common.RESULTS,
         checkpoints: bool = False) -> str | None:  # fmt: skip
    """One colour per variant: each seed's MWM success per iteration on the rollouts' train
    starts (thin), each seed's held-out true-env success at the kept checkpoints (dotted,
    `manager_checkpoint_points`: from the run's cache, computed first with `checkpoints`),
    and the held-out true-env success before and after the CEM, mean ± sample std over the
    seeds (no error bar with one seed)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    drawn = False
    for k, variant in enumerate(variants):
        colour, before, after, last, dotted = f"C{k}", [], [], 0, False
        for seed in seeds:
            folder = common.run_folder(root, preset, seed, variant)
            records = _records(os.path.join(folder, "manager_cem", "metrics.jsonl"))
            result = _result(folder, "manager_cem")
            if not records or result is None:
                continue
            its = [r["iteration"] for r in records]
            ax.plot(its, [r["success"] for r in records], lw=0.8, alpha=0.8, color=colour,
                    label=None if before else f"{variant}: MWM success per iteration")  # fmt: skip
            points = manager_checkpoint_points(folder, compute=checkpoints)
            if points:
                ax.plot([p["iteration"] for p in points], [p["success"] for p in points], ":",
                        marker=".", lw=1.0, color=colour,
                        label=None if dotted else f"{variant}: held-out, true env, "
                        "at checkpoints (per seed)")  # fmt: skip
                dotted = True
            before.append(result["heldout_true_env_before"]["success"])
            after.append(result["heldout_true_env_after"]["success"])
            last = max(last, its[-1])
        if not before:
            continue
        drawn = True
        mean, spread = mean_std([before, after])
        spread = None if None in spread else spread  # one seed: no error bar
        ax.errorbar([0, last], mean, yerr=spread, fmt="o--", color=colour, capsize=3,
                    label=f"{variant}: held-out, true env (n={len(before)} seeds)")  # fmt: skip
        if variant in PAPER_FINAL:
            ax.plot([last], [PAPER_FINAL[variant]], "*", ms=12, color=colour,
                    label=f"paper, {variant}: {PAPER_FINAL[variant]}")  # fmt: skip
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("manager CEM iteration")
    ax.set_ylabel("ultimate success")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    _title(ax, "Fig. 4: manager success during RL", preset)
    return _save(fig, f"fig4_manager_rl_{preset}.png", plt, results)


def fig5(root: str, preset: str, seeds, variants, plt,
         results: str = common.RESULTS) -> tuple[str | None, dict]:  # fmt: skip
    from scope_jax.pipeline.run import RESULTS_FILE

    fig, ax = plt.subplots(figsize=(5.6, 4.4))
    data = {}
    for variant in variants:
        for seed in seeds:
            folder = common.run_folder(root, preset, seed, variant)
            if not os.path.exists(os.path.join(folder, RESULTS_FILE)):
                continue
            points = employee_checkpoint_points(folder)
            if points is None:
                print(f"Fig. 5: {folder} has neither {FIG5_FILE} nor its employee CEM "
                      "checkpoints: left out", file=sys.stderr)  # fmt: skip
                continue
            data[f"{variant}-seed{seed}"] = points
            xs = [p["subgoal_success"] for p in points]
            ys = [p["success"] for p in points]
            ax.plot(xs, ys, "o-", label=f"{variant} s{seed}")
            for p in points:
                ax.annotate(str(p["iteration"]), (p["subgoal_success"], p["success"]),
                            fontsize=7, xytext=(3, 3), textcoords="offset points")  # fmt: skip
    if not data:
        plt.close(fig)
        return None, data
    ax.set_xlabel("employee subgoal success (held-out Φ0 starts, true env)")
    ax.set_ylabel("ultimate success (held-out games)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, title="labels: CEM iteration", title_fontsize=7)
    _title(ax, "Fig. 5: subgoal vs ultimate success over employee checkpoints", preset)
    return _save(fig, f"fig5_subgoal_vs_ultimate_{preset}.png", plt, results), data


def fig6(preset: str, plt, results: str = common.RESULTS) -> str | None:
    path = os.path.join(results, f"subgoal_quality_{preset}.json")
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        table = json.load(fp)["table"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9.6, 4.0))
    names = [v for v in ("llm", "noqty") if v in table]

    def spread(v, figure):  # the sample std over seeds; none with one seed
        return table[v][figure].get("std") or 0.0

    for k, figure in enumerate(("subgoal_success", "success")):
        a.bar([i + 0.38 * k for i in range(len(names))],
              [table[v][figure]["mean"] for v in names], width=0.38,
              yerr=[spread(v, figure) for v in names], capsize=3,
              label=figure.replace("_", " "))  # fmt: skip
    a.set_xticks([i + 0.19 for i in range(len(names))], names)
    a.set_ylim(0, 1)
    a.legend(fontsize=8)
    _title(a, "Fig. 6a: subgoal explainability", preset)
    remaps = sorted((0.0 if v == "llm" else float(v.split("-")[1]), v) for v in table
                    if v == "llm" or v.startswith("remap-"))  # fmt: skip
    for figure, marker in (("subgoal_success", "o-"), ("success", "s-")):
        b.errorbar([p for p, _ in remaps], [table[v][figure]["mean"] for _, v in remaps],
                   yerr=[spread(v, figure) for _, v in remaps], fmt=marker, capsize=3,
                   label=f"ours: {figure.replace('_', ' ')} (± sample std over seeds)")  # fmt: skip
    for k, figure in enumerate(("subgoal success", "success")):
        b.plot(list(PAPER_REMAP), [v[k] for v in PAPER_REMAP.values()], "x", ms=9,
               label=f"paper: {figure}")  # fmt: skip
    b.set_xlabel("proportion p of remapped item names")
    b.set_ylim(0, 1)
    b.legend(fontsize=8)
    _title(b, "Fig. 6b: remapped subgoals", preset)
    return _save(fig, f"fig6_subgoal_quality_{preset}.png", plt, results)


def _save(fig, name: str, plt, results: str = common.RESULTS) -> str:
    os.makedirs(results, exist_ok=True)
    path = os.path.join(results, name)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=("smoke", "quick", "cpu", "paper"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--fig5-seeds", type=int, nargs="+", default=None,
                        help="seeds whose checkpoints Fig. 5 evaluates (default: --seeds; "
                        "about 4 min per run and seed on this CPU the first time)")  # fmt: skip
    parser.add_argument("--variants", nargs="+", default=["llm", "hand", "flat"])
    parser.add_argument("--no-checkpoints", action="store_true",
                        help="Fig. 4 without measuring the manager's checkpoints where a run "
                        "has no cached points (about 26 min per run on this CPU, two "
                        "runs side by side)")  # fmt: skip
    parser.add_argument("--root", default=common.DEFAULT_ROOT)
    parser.add_argument("--results", default=common.RESULTS, help="where the figures go")
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    common.enable_compilation_cache(args.root)
    written = [fig4(args.root, args.preset, args.seeds, args.variants, plt, args.results,
                    checkpoints=not args.no_checkpoints)]  # fmt: skip
    fig5_seeds = args.seeds if args.fig5_seeds is None else args.fig5_seeds
    path5, data5 = fig5(args.root, args.preset, fig5_seeds, args.variants, plt, args.results)
    written += [path5, fig6(args.preset, plt, args.results)]
    if data5:  # the points, the code that drew them and the commit of each run they came from
        made = {}
        for key in data5:
            variant, seed = key.rsplit("-seed", 1)
            made[key] = common.run_made_by(
                common.run_folder(args.root, args.preset, int(seed), variant)
            )
        record = {**common.CODE_AT_START, "runs_made_by": made, "points": data5}
        with open(os.path.join(args.results, f"fig5_points_{args.preset}.json"), "w") as fp:
            json.dump(record, fp, indent=2)
    for path in written:
        if path:
            print(f"written: {path}")
    if not any(written):
        print("no finished run to draw", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
