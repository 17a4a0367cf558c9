"""Manager RL variants on one finished run: the `manager_cem` stage redone with other
options, everything upstream (data, autoencoder, EWM, employee, imitation manager) shared.

    python experiments/manager_rl.py --run runs/cpu-llm-seed0 --variants kept0 longer

Each variant is a run folder `<run>-mrl-<variant>` whose other stages are links to the
base run's, so only `manager_cem` trains; its held-out figures (true env before and
after, the same games in the MWM) are read from that stage's result.  The base run's own
`manager_cem` is the `preset` row.  Same keys as the base run: a variant differs from it
only by its options, so the rows are paired on the same held-out games.

Writes `experiments/results/manager_rl_<preset>_seed<k>.{json,md}` and, per variant, the
MWM success per iteration (`..._seed<k>.png`).

`--manager-examples N`: the variants start from a weaker imitation manager, the `manager`
stage redone on N of the train proposals (the preset's number otherwise) in a folder
`<run>-mgr<N>` whose other stages are the run's; the variants' folders are made from it.
Does the CEM lift where the manager it starts from has more to learn?

`--eval-games N`: every variant's before and after on N held-out games (the base run's
row, on the preset's number, is left out; ask for `preset` to have the preset's CEM on
the same N games).

`--employee-cem V`: the run's employee comes from `employee_rl.py`'s variant V (e.g. a
`<run>-erl-V` folder, with the run's `manager` linked into it): the budget is the
preset's with that variant's employee CEM, so the stages load.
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

# The greedy-rollout variants' shared changes: 1e-3 (a rate that moves decisions) with the
# rollouts' manager decoding greedily.
GREEDY_1E3 = {"learning_rate": 1e-3, "greedy_rollout_manager": True}

# Each variant: (what it tests, changes to CEMConfig, changes to ManagerCEMBudget).
VARIANTS = {
    "preset": ("the preset as it is (reproduces the base run's stage, and adds per-game "
               "outcomes when the base run has none)", {}, {}),
    "kept0": ("kept failures weigh 0 (successes alone are learnt)",
              {"kept_failure_weight": 0.0}, {}),
    "kept0.25": ("a kept failure weighs a quarter of a success",
                 {"kept_failure_weight": 0.25}, {}),
    "longer": ("60 iterations (3x the cpu preset's 20), kept failures at 0, the preset's rate",
               {"kept_failure_weight": 0.0}, {"iterations": 60}),
    "wider": ("4x the rollouts per iteration (64) and batch (64), kept failures at 0, the "
              "preset's rate",
              {"kept_failure_weight": 0.0, "n_rollouts": 64, "batch_size": 64}, {}),
    "lr1e-4": ("Appendix B's learning rate, 1e-4 (the presets' since 2026-12-17, 1e-3 before)",
               {"learning_rate": 1e-4}, {}),
    "no-explore": ("no random subgoals in the rollouts (exploration 0, not 0.1)",
                   {"exploration": 0.0}, {}),
    "tasks": ("starts from the empty inventories of train tasks, not Φ0 states",
              {}, {"starts": "tasks"}),
    "phi0-60": ("60 iterations from the preset's Φ0 starts, its options otherwise (the control "
                "of generated-60)", {}, {"iterations": 60}),
    "generated-60": ("60 iterations from the empty inventories of task instances drawn afresh "
                     "as the demonstrations' generator draws them, none a held-out or ADaPT "
                     "game (not the paper's: the quick manager's losses are on games it has "
                     "not seen, not on train tasks)", {}, {"starts": "generated",
                                                           "iterations": 60}),
    "x10": ("200 iterations (10x the cpu preset's 20), the preset's options otherwise (does "
            "a lift come with budget?)", {}, {"iterations": 200}),
    "replay-early": ("replay from 64 buffered tuples, not 4,096 (never reached in 20 "
                     "iterations of 16 rollouts: every update learns from one rollout alone)",
                     {"replay_after": 64}, {}),
    "reached": ("a success teaches only its reached subgoals (not the proposals the "
                "employee failed on)", {"learn_unreached_subgoals": False}, {}),
    "nll": ("the CEM step on the NLL alone, not the imitation objective (whose latent-match "
            "term, on the policy's own sampled texts, turned the employee's CEM harmful)",
            {"imitation_loss": False}, {}),
    "demos": ("the control: the same CEM steps, every batch drawn from the imitation "
              "manager's own train rows instead of its rollouts", {"demonstration_share": 1.0},
              {}),
    "demos-half": ("half of every batch from the imitation rows, half from the rollouts",
                   {"demonstration_share": 0.5}, {}),
    "lr1e-3": ("10x Appendix B's rate (1e-3) on the NLL alone: at 1e-4, 20 iterations changed "
               "7 of 256 held-out outcomes; at 1e-3 under the imitation objective success "
               "fell 0.379 -> 0.219", {"learning_rate": 1e-3}, {}),
    "lr1e-3-longer": ("1e-3 on the NLL alone for 60 iterations (3x the cpu preset's 20)",
                      {"learning_rate": 1e-3}, {"iterations": 60}),
    "lr1e-3-tasks": ("1e-3 on the NLL alone, the rollouts from train tasks' empty "
                     "inventories (as the held-out games start) instead of Φ0 states",
                     {"learning_rate": 1e-3}, {"starts": "tasks"}),
    "lr1e-3-demos-half": ("1e-3 on the NLL alone, half of every batch from the imitation "
                          "manager's own train rows", {"learning_rate": 1e-3,
                                                       "demonstration_share": 0.5}, {}),
    "lr1e-3-demos": ("the control at 1e-3: the same CEM steps, every batch from the imitation "
                     "manager's own train rows (does the step itself harm, or the rollouts' "
                     "tuples?)", {"learning_rate": 1e-3, "demonstration_share": 1.0}, {}),
    "lr1e-3-demos-imitation": ("the control of the control: every batch from the imitation "
                               "rows under the imitation objective at 1e-3, the imitation "
                               "stage's own rate and loss (continued imitation: what the "
                               "step alone does)", {"learning_rate": 1e-3,
                               "demonstration_share": 1.0, "imitation_loss": True}, {}),
    "lr1e-3-greedy": ("1e-3 with the rollouts' manager greedy (10% random subgoals alone "
                      "vary it): the sampled proposals of easy Φ0 successes, learnt at 1e-3, "
                      "harmed even in the true env while the imitation rows at 1e-3 did not",
                      GREEDY_1E3, {}),
    "lr1e-3-greedy-explore0.3": ("1e-3, the rollouts' manager greedy, 30% random subgoals "
                                 "(more alternatives for the successes to select)",
                                 {**GREEDY_1E3, "exploration": 0.3}, {}),
    "lr1e-3-greedy-no-explore": ("1e-3, greedy rollouts, no random subgoals: the CEM then "
                                 "teaches the greedy manager its own proposals (self-"
                                 "distillation: what is left when nothing new is tried)",
                                 {**GREEDY_1E3, "exploration": 0.0}, {}),
    "lr1e-3-greedy-no-explore-128": ("self-distillation (as lr1e-3-greedy-no-explore) from "
                                     "8x the rollouts per iteration (128), the same batch and "
                                     "updates: is its harm the few distinct tuples each "
                                     "update re-fits (~25 an iteration at 16 rollouts)?",
                                     {**GREEDY_1E3, "exploration": 0.0, "n_rollouts": 128},
                                     {}),
    "lr1e-3-replay-early": ("1e-3 with replay from 64 buffered tuples, not 4,096: at 16 "
                            "rollouts (~30 tuples) an iteration the buffer never reaches "
                            "4,096 in 20 iterations, so every update fits one iteration's "
                            "tuples; Appendix B's 256 rollouts reach it in about 5",
                            {"learning_rate": 1e-3, "replay_after": 64}, {}),
    "lr1e-3-greedy-replay-early": ("1e-3, greedy rollouts, replay from 64 buffered tuples",
                                   {**GREEDY_1E3, "replay_after": 64}, {}),
    "lr1e-3-greedy-tasks": ("1e-3, the rollouts' manager greedy, from train tasks' empty "
                            "inventories (as the held-out games start: fewer easy "
                            "successes, so keeping them selects more)",
                            GREEDY_1E3, {"starts": "tasks"}),
    "lr1e-3-greedy-explore0.3-tasks": ("1e-3, greedy rollouts, 30% random subgoals, from "
                                       "train tasks' empty inventories",
                                       {**GREEDY_1E3, "exploration": 0.3},
                                       {"starts": "tasks"}),
    "lr1e-3-greedy-gate-off": ("1e-3, greedy rollouts, the EWM's gate off (the MWM nearest "
                               "the world)", {**GREEDY_1E3, "ewm_gate": False}, {}),
    "lr1e-3-reached": ("1e-3, a success teaching only its reached subgoals: under the MWM's "
                       "revert about half of a success's proposals failed and left the state "
                       "as it was, and the default learns them too", {"learning_rate": 1e-3,
                       "learn_unreached_subgoals": False}, {}),
    "gate-off": ("the EWM's network accepting every action, the preset's rate: the MWM is "
                 "the strict symbolic step alone (which meets the EWM target where the "
                 "calibrated gate rejects 9% of valid actions)", {"ewm_gate": False}, {}),
    "lr1e-3-gate-off": ("1e-3 with the EWM's gate off", {"learning_rate": 1e-3,
                                                         "ewm_gate": False}, {}),
    "lr1e-3-wider": ("1e-3 with 4x the rollouts per iteration (64) and batch (64): does the "
                     "harm at a rate that moves decisions come from too few samples per "
                     "update?", {"learning_rate": 1e-3, "n_rollouts": 64, "batch_size": 64},
                     {}),
    "select": ("a success teaches only where the greedy manager, from the same start and "
               "without exploration, fails (not the paper's: from Φ0 starts nearly every "
               "rollout succeeds, so the paper's filter keeps what the greedy manager "
               "already does), kept failures at 0, the preset's rate",
               {"select_over_greedy": True, "kept_failure_weight": 0.0}, {}),
    "lr1e-3-select": ("1e-3, a success teaching only where the greedy manager fails, kept "
                      "failures at 0", {"learning_rate": 1e-3, "select_over_greedy": True,
                                        "kept_failure_weight": 0.0}, {}),
    "select-demos-half": ("a success teaching only where the greedy manager fails (the new "
                          "information), half of every batch from the imitation rows (the "
                          "anchor that stopped the forgetting), kept failures at 0, the "
                          "preset's rate", {"select_over_greedy": True,
                                            "kept_failure_weight": 0.0,
                                            "demonstration_share": 0.5}, {}),
    "select-demos-half-x10": ("select-demos-half for 200 iterations (10x the cpu preset's 20)",
                              {"select_over_greedy": True, "kept_failure_weight": 0.0,
                               "demonstration_share": 0.5}, {"iterations": 200}),
    "lr1e-3-select-demos-half": ("select-demos-half at 1e-3",
                                 {"learning_rate": 1e-3, "select_over_greedy": True,
                                  "kept_failure_weight": 0.0, "demonstration_share": 0.5}, {}),
    "lr1e-3-select-demos-half-tasks": ("select-demos-half at 1e-3, the rollouts from train "
                                       "tasks' empty inventories (where the greedy manager "
                                       "fails more often, so more rollouts improve on it)",
                                       {"learning_rate": 1e-3, "select_over_greedy": True,
                                        "kept_failure_weight": 0.0,
                                        "demonstration_share": 0.5}, {"starts": "tasks"}),
    "lr1e-3-select-demos-half-tasks-64": ("lr1e-3-select-demos-half-tasks from 4x the "
                                          "rollouts per iteration (64), the same batch and "
                                          "updates: at 16 an improving rollout turned up in "
                                          "4 of 20 iterations, and about a tenth of train "
                                          "tasks is improvable at 8 rollouts a task",
                                          {"learning_rate": 1e-3, "select_over_greedy": True,
                                           "kept_failure_weight": 0.0,
                                           "demonstration_share": 0.5, "n_rollouts": 64},
                                          {"starts": "tasks"}),
    "lr1e-3-select-kept": ("1e-3, a success teaching only where the greedy manager fails, "
                           "kept failures as the preset (15% at a success's weight)",
                           {"learning_rate": 1e-3, "select_over_greedy": True}, {}),
    "lr1e-3-true-env": ("1e-3 with the rollouts in the true env's rules instead of the MWM "
                        "(a diagnostic, not the method: does the CEM harm where its world "
                        "is right?)", {"learning_rate": 1e-3, "world_model": "true_env"}, {}),
    "lr1e-3-tasks-demos-half": ("1e-3, empty-inventory starts and half of every batch from "
                                "the imitation rows (the two that each removed part of the "
                                "harm)", {"learning_rate": 1e-3, "demonstration_share": 0.5},
                                {"starts": "tasks"}),
}  # fmt: skip


def variant_budget(budget, variant: str):
    _, cem_changes, stage_changes = VARIANTS[variant]
    part = budget.manager_cem
    part = dataclasses.replace(
        part, cem=dataclasses.replace(part.cem, **cem_changes), **stage_changes
    )
    return dataclasses.replace(budget, manager_cem=part)


def _linked_but(base: str, suffix: str, redone: tuple[str, ...]) -> str:
    """`<base>-<suffix>`: links to the data and every stage of `base` but `redone`."""
    from common import linked_folder

    from scope_jax.pipeline.stages import STAGES

    return linked_folder(base, suffix, [p for p in ("data", *STAGES) if p not in redone])


def variant_folder(base: str, variant: str) -> str:
    """`<base>-mrl-<variant>`: links to every stage of `base` but manager_cem and evaluation."""
    return _linked_but(base, f"mrl-{variant}", ("manager_cem", "evaluation"))


def with_manager_examples(budget, examples: int):
    """The budget with the imitation manager trained on `examples` train proposals."""
    return dataclasses.replace(
        budget, manager=dataclasses.replace(budget.manager, examples=examples)
    )


def with_eval_games(budget, games: int):
    """The budget with the manager CEM's before / after figures on `games` held-out games."""
    return dataclasses.replace(
        budget, manager_cem=dataclasses.replace(budget.manager_cem, eval_games=games)
    )


def weaker_manager_folder(base: str, examples: int) -> str:
    """`<base>-mgr<N>`: links to the stages `manager` does not feed, its own `manager`
    (trained there) and no `manager_cem` or evaluation."""
    return _linked_but(base, f"mgr{examples}", ("manager", "manager_cem", "evaluation"))


def stage_figures(folder: str) -> dict:
    """The held-out figures of a finished manager_cem stage, and its MWM curve."""
    from scope_jax.training.loops import METRICS_FILE

    with open(os.path.join(folder, "manager_cem", "result.json")) as fp:
        result = json.load(fp)
    m = result["metrics"]
    before, after = m["heldout_true_env_before"], m["heldout_true_env_after"]
    # Per-game outcomes (runs made before they were recorded have none).
    solved = {
        "before": before.get("solved"),
        "after": after.get("solved"),
        "mwm_before": before.get("mwm_solved"),
        "mwm_after": after.get("mwm_solved"),
    }
    with open(os.path.join(folder, "manager_cem", METRICS_FILE)) as fp:
        logged = [json.loads(line) for line in fp if line.strip()]
    curve = [row["success"] for row in logged]
    # `select_over_greedy`'s baseline: the greedy manager's MWM success from the same starts,
    # and the share of rollouts that succeeded where it failed (absent without the option);
    # the learning step's gradient and Adam-step norms (absent from runs made before them).
    extra = {
        f"{name}_per_iteration": [row[name] for row in logged]
        for name in ("greedy_success", "improvements", "grad_norm", "update_norm")
        if logged and name in logged[0]
    }
    return {
        "games": before["games"],
        "true_env_before": before["success"],
        "true_env_after": after["success"],
        "gain": after["success"] - before["success"],
        "mwm_before": before.get("mwm_success"),
        "mwm_after": after.get("mwm_success"),
        "subgoal_success_before": before["subgoal_success"],
        "subgoal_success_after": after["subgoal_success"],
        "iterations": m["iterations"],
        "mwm_success_per_iteration": curve,
        "wall_s": result["wall_s"],
        "solved": solved,
        **extra,
    }


def sign_test(base: str | None, new: str | None) -> dict | None:
    """Exact two-sided sign test (McNemar's exact form) on two '0'/'1' per-game strings of
    the same games: the games `new` solves and `base` does not, and the reverse."""
    if base is None or new is None:
        return None
    if len(base) != len(new):
        raise ValueError(f"outcome strings of {len(base)} and {len(new)} games")
    wins = sum(1 for a, b in zip(base, new, strict=True) if b == "1" and a == "0")
    losses = sum(1 for a, b in zip(base, new, strict=True) if a == "1" and b == "0")
    return sign_test_of_counts(wins, losses)


def sign_test_of_counts(wins: int, losses: int) -> dict:
    """The exact two-sided sign test of `wins` against `losses` differing games."""
    from math import comb

    n = wins + losses
    tail = sum(comb(n, k) for k in range(min(wins, losses) + 1)) / 2**n if n else 0.5
    return {"wins": wins, "losses": losses, "p_two_sided": min(1.0, 2 * tail)}


def sign_test_cell(test: dict | None) -> str:
    """A sign test as a table cell: "won / lost, p" ("-" when there is none)."""
    return f"{test['wins']} / {test['losses']}, {test['p_two_sided']:.2g}" if test else "-"


def table(rows: dict, base: str) -> str:
    lines = [
        f"Manager RL variants on `{base}` (only `manager_cem` redone; the same held-out games)",
        "",
        "| variant | what | iterations | held-out true env, before -> after (gain) "
        "| sign test after vs before: won / lost, p | same games in the MWM, before -> after "
        "| wall |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        mwm = (
            f"{r['mwm_before']:.3f} -> {r['mwm_after']:.3f}"
            if r.get("mwm_before") is not None
            else "-"
        )
        test = sign_test_cell(r.get("sign_test_after_vs_before"))
        lines.append(
            f"| {name} | {r['about']} | {r['iterations']} | {r['true_env_before']:.3f} -> "
            f"{r['true_env_after']:.3f} ({r['gain']:+.3f}) | {test} | {mwm} "
            f"| {r['wall_s'] / 60:.1f} min |"
        )
    lines.append("")
    lines.append(
        f"{next(iter(rows.values()))['games']} held-out games each, from empty inventories, "
        "greedy manager and employee; the sign test is exact and two-sided over the games "
        "whose outcome differs."
    )
    sized = {n: r for n, r in rows.items() if r.get("grad_norm_per_iteration")}
    if sized:
        mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
        lines += [
            "",
            "The learning step's sizes, mean over the iterations (each iteration's "
            "figure is the mean over its updates that moved):",
            "",
            "| variant | gradient global norm | Adam step global norm |",
            "|---|---|---|",
        ]
        lines += [
            f"| {n} | {mean(r['grad_norm_per_iteration']):.3f} | "
            f"{mean(r['update_norm_per_iteration']):.4f} |"
            for n, r in sized.items()
        ]
    return "\n".join(lines)


def plot(rows: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, r in rows.items():
        curve = r["mwm_success_per_iteration"]
        ax.plot(range(1, len(curve) + 1), curve, label=name, lw=1)
        ax.scatter([0, len(curve)], [r["true_env_before"], r["true_env_after"]], s=12)
    ax.set_xlabel("manager CEM iteration")
    ax.set_ylabel("success (lines: MWM rollouts; dots: true env)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument("--variants", nargs="+", default=["kept0"], choices=sorted(VARIANTS))
    parser.add_argument(
        "--tag",
        default="",
        help="appended to the result files' name (manager_rl_<preset>_seed<k>_<tag>.*), so "
        "that another set of variants does not write over an earlier one",
    )
    import employee_rl

    parser.add_argument(
        "--employee-cem",
        default="preset",
        choices=sorted(employee_rl.VARIANTS),
        help="the employee_cem variant of experiments/employee_rl.py the run's employee was "
        "made with (its folder's employee_cem stage; `preset`: the preset's)",
    )
    parser.add_argument(
        "--manager-examples",
        type=int,
        default=None,
        help="redo the imitation manager on this many train proposals first (in "
        "<run>-mgr<N>) and run the variants from it: a weaker start (default: the run's)",
    )
    parser.add_argument(
        "--eval-games",
        type=int,
        default=None,
        help="measure each variant before and after on this many held-out games, not the "
        "preset's manager_cem.eval_games (the quick preset's 32 cannot show a 0.05 lift); the "
        "base run's own row, measured on the preset's games, is then left out and the "
        "folders are <run>-mrl-<variant>-g<N>",
    )
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    from scope_jax.data.storage import load_dataset
    from scope_jax.pipeline.run import read_run, run_budget
    from scope_jax.pipeline.stages import run_stages
    from scope_jax.presets import get_preset
    from scope_jax.provenance import provenance

    made_by, started = (
        provenance(),
        datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    )
    run = read_run(args.run)
    if run is None:
        parser.error(f"{args.run} holds no run (run.json)")
    # A base whose manager_cem has not run (e.g. one made of linked stages, with another
    # employee) has no base row: ask for the `preset` variant instead.
    has_base = os.path.exists(os.path.join(args.run, "manager_cem", "result.json"))
    spec = get_preset(run["preset"])
    budget = employee_rl.variant_budget(run_budget(run["preset"], run["subgoals"]),
                                        args.employee_cem)  # fmt: skip
    dataset = load_dataset(os.path.join(args.run, "data"))
    if args.manager_examples is not None:
        if args.manager_examples < 1:
            parser.error(f"--manager-examples must be >= 1, got {args.manager_examples}")
        budget = with_manager_examples(budget, args.manager_examples)
        base = weaker_manager_folder(args.run, args.manager_examples)
        run_stages(spec.models, dataset, base, run["seed"], budget, ("manager",),
                   progress=not args.quiet)  # fmt: skip
        has_base = False  # its manager_cem is the `preset` variant's
    else:
        base = args.run
    suffix = ""
    if args.eval_games is not None:
        if args.eval_games < 1:
            parser.error(f"--eval-games must be >= 1, got {args.eval_games}")
        budget = with_eval_games(budget, args.eval_games)
        has_base, suffix = False, f"-g{args.eval_games}"  # the base row's games are others
    rows = {}
    if has_base:
        rows["base"] = {"about": "the base run's own stage", **stage_figures(args.run)}
    for variant in args.variants:
        out = variant_folder(base, variant + suffix)
        began = time.perf_counter()
        run_stages(spec.models, dataset, out, run["seed"], variant_budget(budget, variant),
                   ("manager_cem",), progress=not args.quiet)  # fmt: skip
        rows[variant] = {"about": VARIANTS[variant][0], **stage_figures(out),
                         "this_call_s": time.perf_counter() - began}  # fmt: skip
        solved = rows[variant]["solved"]
        rows[variant]["sign_test_after_vs_before"] = sign_test(solved["before"], solved["after"])
        print(table(rows, base), flush=True)
    command = "python experiments/manager_rl.py " + " ".join(map(shlex.quote, argv or sys.argv[1:]))
    stem = os.path.join(RESULTS, f"manager_rl_{run['preset']}_seed{run['seed']}")
    stem += f"_{args.tag}" if args.tag else ""
    with open(stem + ".json", "w") as fp:
        json.dump({"command": command, "started": started, "run": run, "provenance": made_by,
                   "manager_examples": args.manager_examples, "base": base,
                   "variants": rows}, fp, indent=2, sort_keys=True)  # fmt: skip
        fp.write("\n")
    text = table(rows, base)
    with open(stem + ".md", "w") as fp:
        fp.write(f"Command: `{command}` (started {started}; commit {made_by.get('commit')}, "
                 f"dirty {made_by.get('dirty')})\n\n{text}\n")  # fmt: skip
    plot(rows, stem + ".png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
