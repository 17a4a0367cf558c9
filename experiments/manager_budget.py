"""The agent with imitation managers trained on more examples, the employee fixed.

    python experiments/manager_budget.py --run runs/quick-hand-seed0 --examples 24000

The manager's twin of `employee_budget.py`. Why: at the quick preset the hand-engineered
row loses to its own employee under fixed hand sequences, and `manager_ceiling.py` puts
the loss on the manager; its imitation reaches a lower held-out exact match on the hand
subgoals (whole inventories) than on the LLM's (short ones) with the same 8,000 examples.
Is the manager's imitation budget the cause?

For a finished run (`--run`), each `--examples N` trains the imitation manager on N
examples in a folder `<run>-mgr<N>` (its data, autoencoder and latents are links to the
run's; nothing else is trained), every other option of the preset's `manager` stage as it
is. Each manager then leads the run's employee (after its CEM) on ADaPT's 200 games and on
the run's test games in the true env, as the evaluation stage plays them, beside the
run's own imitation manager (the manager CEM's start) and its manager after CEM. No
manager CEM is run for the new managers, so the fair comparison is with the run's
imitation manager: each row's per-game outcomes are compared with it by an exact two-sided
sign test. All rows on the same games and keys.

Writes `experiments/results/manager_budget_<preset>_seed<k>_<subgoals>.{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import common

LINKED = ("data", "autoencoder", "latents")
IMITATION = "imitation (the run's)"


def manager_folder(run: str, examples: int) -> str:
    """`<run>-mgr<N>`: links to the run's data and the stages the manager needs."""
    return common.linked_folder(run, f"mgr{examples}", LINKED)


def rows_of(managers: dict, played: dict) -> dict:
    """{name: row}: each manager ({name: (examples, params, stage metrics or None)})'s
    figures on every set played (`common.play_sets`' output), with its imitation metrics;
    every row but the run's imitation manager's has, per set, its sign test against it."""
    from manager_rl import sign_test

    rows = {}
    for name, (examples, _, metrics) in managers.items():
        proposals = (metrics or {}).get("heldout_proposals", {})
        rows[name] = {
            "examples": examples,
            "heldout_exact_match": proposals.get("exact_match"),
            "heldout_token_accuracy": proposals.get("token_accuracy"),
            "sets": {},
        }
        for set_name, by_name in played.items():
            r = dict(by_name[name])
            if name != IMITATION:
                r["sign_test"] = sign_test(by_name[IMITATION]["solved"], r["solved"])
            rows[name]["sets"][set_name] = r
    return rows


def table(data: dict) -> str:
    from manager_rl import sign_test_cell

    lines = [
        common.provenance_line(data),
        "",
        f"The agent of `{data['folder']}` ({data['run']['subgoals']} subgoals) with other "
        "imitation managers, its employee after CEM, in the true env; the sign test is "
        "against the run's imitation manager on the same games and keys.",
        "",
        "| manager | imitation examples | held-out proposals: exact match / token accuracy "
        "| set | success | by plan length | sign test: won / lost, p | invalid-action rate |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in data["rows"].items():
        exact, tokens = row["heldout_exact_match"], row["heldout_token_accuracy"]
        fit = "-" if exact is None else f"{exact:.3f} / {tokens:.3f}"
        for set_name, r in row["sets"].items():
            buckets = ", ".join(f"{b}: {v['success']:.3f}"
                                for b, v in r["success_by_plan_length"].items()
                                if v.get("success") is not None)  # fmt: skip
            test = sign_test_cell(r["sign_test"]) if "sign_test" in r else "-"
            lines.append(f"| {name} | {row['examples']} | {fit} | {set_name} ({r['games']}) | "
                         f"{r['success']:.3f} | {buckets} | {test} | "
                         f"{r['invalid_action_rate']:.3f} |")  # fmt: skip
    lines += ["", "Greedy manager and employee with the preset's acting options (sampled "
              "retry, redrawn proposals); the evaluation stage's key for every row."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished run whose agent loads")
    parser.add_argument("--examples", type=int, nargs="+", required=True)
    parser.add_argument("--results", default=common.RESULTS)
    args = parser.parse_args(argv)
    if any(n < 1 for n in args.examples):
        parser.error(f"--examples must all be >= 1, got {args.examples}")
    started, began = common.now(), time.perf_counter()
    from scope_jax.pipeline.stages import run_stages
    from scope_jax.pipeline.trained import load_run, stage_outputs

    run = load_run(args.run)
    budget, seed = run.budget, run.identity["seed"]
    imitation = run_stages(run.config, run.dataset, run.folder, seed, budget, ("manager",),
                           progress=False)["manager"]  # fmt: skip
    own = imitation.metrics.get("train_examples", budget.manager.examples)
    managers = {
        IMITATION: (own, imitation.outputs, imitation.metrics),
        "after CEM (the run's)": (
            own,
            stage_outputs(run, "manager_cem"),
            None,
        ),  # fmt: skip
    }
    for n in args.examples:
        changed = dataclasses.replace(budget, manager=dataclasses.replace(budget.manager,
                                                                          examples=n))  # fmt: skip
        done = run_stages(run.config, run.dataset, manager_folder(args.run, n), seed, changed,
                          ("manager",), progress=True)["manager"]  # fmt: skip
        # The split may hold fewer examples than asked for: the stage uses them all (two
        # such N train the same manager, and the row is named by the rows it used).
        used = done.metrics.get("train_examples", n)
        managers[f"imitation, {used} examples"] = (used, done.outputs, done.metrics)
    played = common.play_sets(run, {name: params for name, (_, params, _) in managers.items()},
                              budget.evaluation.test_games, role="manager")  # fmt: skip
    rows = rows_of(managers, played)
    for name, row in rows.items():
        print(name, {s: round(r["success"], 3) for s, r in row["sets"].items()}, flush=True)
    data = {**common.provenance(argv, started, began), "run": run.identity,
            "folder": args.run, "rows": rows}  # fmt: skip
    stem = f"manager_budget_{run.identity['preset']}_seed{seed}_{run.identity['subgoals']}"
    common.write_results(stem, data, table(data), args.results)
    print(table(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
