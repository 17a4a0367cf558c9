"""Where the MWM's verdict departs from the world's, option by option, for one finished run
(nothing is trained).

    python experiments/mwm_agreement.py --run runs/cpu-llm-seed0

The manager-RL issue asks that the MWM agree with the world: for the imitation manager on
the manager CEM stage's held-out games, MWM success within 0.05 of the true env's. The
stage records one MWM figure, with all of its options at once. This script measures the
same manager on the same games, key and models in the true env (the evaluation's measure)
and in the MWM with one option of the stage's CEM changed at a time
(`manager_cem.world_model_variants`):

* `preset`: the stage's own MWM (checked equal to the stage's recorded figure, game for
  game);
* `no-revert`: an unreached subgoal keeps the state its episode reached, as the world does,
  instead of returning the start state (the paper's MWM reverts);
* `gate-off`: the EWM's network accepts every action, so the strict rules alone decide
  validity (a craft must be among the task's commands);
* `gate-off-no-revert`: both;
* `true-env-rules`: the CEM's rollout code stepping the true env's rules (no EWM, no
  revert): what is left is the rollout code's own difference from the evaluation's.

Per variant: success, its difference from the true env's, and the games each side alone
solves, with an exact sign test over them.

Writes `experiments/results/mwm_agreement_<preset>_seed<k>[_<tag>].{json,md}`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import common
from manager_rl import sign_test, sign_test_cell, with_eval_games

TARGET_GAP = 0.05  # |MWM - true env|, the manager-RL issue's
VARIANTS = {  # name: (what, the CEM options it changes)
    "preset": ("the stage's MWM (its options as run)", {}),
    "no-revert": ("an unreached subgoal keeps what its episode did",
                  {"revert_unreached": False}),
    "gate-off": ("the EWM's network accepts every action (strict rules alone)",
                 {"ewm_gate": False}),
    "gate-off-no-revert": ("both", {"ewm_gate": False, "revert_unreached": False}),
    "true-env-rules": ("the CEM's rollout code in the true env's rules",
                       {"world_model": "true_env"}),
}  # fmt: skip


def gap_row(true_env: dict, measured: dict) -> dict:
    """One variant against the true env on the same games: success, difference, and the
    games only one side solves."""
    mwm, world = measured["mwm_solved"], true_env["solved"]
    if len(mwm) != len(world):
        raise ValueError(f"{len(mwm)} MWM games against {len(world)} true-env games")
    return {
        "mwm_success": measured["mwm_success"],
        "minus_true_env": measured["mwm_success"] - true_env["success"],
        # wins: games only the MWM solves; losses: games only the true env solves.
        "sign_test": sign_test(world, mwm),
        "within_target": abs(measured["mwm_success"] - true_env["success"]) <= TARGET_GAP,
        "options": measured["options"],
        "mwm_solved": mwm,
    }


def check_against_stage(folder: str, true_env: dict, preset: dict) -> None:
    """Raise unless the true env and the stage's own MWM repeat the manager CEM stage's
    recorded before figures game for game (else these are not the stage's measure)."""
    with open(os.path.join(folder, "manager_cem", "result.json")) as fp:
        before = json.load(fp)["metrics"]["heldout_true_env_before"]
    pairs = (("true env", true_env["solved"], before.get("solved")),
             ("MWM", preset["mwm_solved"], before.get("mwm_solved")))  # fmt: skip
    for name, ours, theirs in pairs:
        if theirs is None:
            raise RuntimeError(f"{folder}: the manager CEM stage recorded no per-game "
                               f"{name} outcomes to check against")  # fmt: skip
        if ours != theirs:
            raise RuntimeError(f"{folder}: the {name}'s held-out games differ from the "
                               "manager CEM stage's own before figure")  # fmt: skip


def table(data: dict) -> str:
    true_env = data["true_env"]
    # Files written before --eval-games have no `eval_games`: theirs are the stage's games.
    which = "the manager CEM stage's" if data.get("eval_games") is None else "the first"
    lines = [
        f"The imitation manager on {which} {true_env['games']} held-out "
        f"games of `{data['folder']}`, in the true env and in the MWM with one option "
        "changed at a time (the same games, key and models)",
        "",
        f"True env (the evaluation's measure): **{true_env['success']:.3f}**.",
        "",
        "| world model | what changes | success | minus true env "
        "| games only the MWM / only the true env solves, p | within 0.05 |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in data["rows"].items():
        what = VARIANTS[name][0]
        lines.append(
            f"| {name} | {what} | {row['mwm_success']:.3f} | {row['minus_true_env']:+.3f} "
            f"| {sign_test_cell(row['sign_test'])} | {'yes' if row['within_target'] else 'no'} |"
        )
    lines += [
        "",
        "The sign test is exact and two-sided over the games whose outcome differs between "
        "the true env and the variant.",
        "",
        common.provenance_line(data),
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--tag", default="")
    parser.add_argument("--results", default=common.RESULTS, help="where the table goes")
    parser.add_argument("--eval-games", type=int, default=None,
                        help="measure on this many held-out games instead of the stage's "
                        "manager_cem.eval_games (the quick preset's 32 cannot show a 0.05 "
                        "gap); the stage's own figure is then not checked against")  # fmt: skip
    args = parser.parse_args(argv)
    if args.eval_games is not None and args.eval_games < 1:
        parser.error(f"--eval-games must be >= 1, got {args.eval_games}")
    if not os.path.exists(os.path.join(args.run, "manager_cem", "result.json")):
        parser.error(f"{args.run} holds no run with a finished manager_cem stage")
    from scope_jax.pipeline import manager_cem
    from scope_jax.pipeline.trained import stage_inputs

    started, began = common.now(), time.perf_counter()
    run, ctx, inputs = stage_inputs(args.run, manager_cem)
    variants = {name: VARIANTS[name][1] for name in args.variants}
    budget = run.budget
    if args.eval_games is not None:
        budget = with_eval_games(budget, args.eval_games)
    measured = manager_cem.world_model_variants(ctx, inputs, budget, variants)
    true_env = measured.pop("true_env")
    if "preset" in measured and args.eval_games is None:
        check_against_stage(args.run, true_env, measured["preset"])
    rows = {name: gap_row(true_env, m) for name, m in measured.items()}
    meta = common.provenance(argv, started, began, run.identity["preset"])
    data = {**meta, "run": run.identity, "folder": args.run, "target_gap": TARGET_GAP,
            "eval_games": args.eval_games,
            "true_env": {k: true_env[k] for k in ("games", "success", "subgoal_success",
                                                  "solved")},
            "rows": rows}  # fmt: skip
    stem = f"mwm_agreement_{run.identity['preset']}_seed{run.identity['seed']}" + (
        f"_{args.tag}" if args.tag else ""
    )
    common.write_results(stem, data, table(data), args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
