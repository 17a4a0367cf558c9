"""Why a finished run's agent loses the games it loses, proposal by proposal.

    python experiments/stall_trace.py --run <llm run> --versus <flat run> --plans 3 8

The run's agent replays its evaluation's test games whose planner plan has `--plans LO HI`
steps (each game with its key in the evaluation stage's batch, so every outcome must
repeat the evaluation's, or the script stops). Every proposal its manager made is sorted
by what became of it (`evaluation.reports.proposal_kinds`): unparseable, already held,
reached, or missed, and a missed one by how many steps the planner, aiming at the
proposal's items, takes from the inventory it was proposed at until it holds them
(`planning.planner.steps_to_hold`): within one employee episode's steps (the employee
missed it), beyond them (the proposal is bigger than an episode), or never (the task's
commands cannot make it). Flags say whether it repeats the previous, missed proposal,
whether its episode changed the inventory at all, and whether the planner's way to the
goal ever holds it (`planning.planner.steps_to_subgoal`). The figures are given for the
lost games, for the lost games that `--versus` (another run on the same test games, e.g.
the non-hierarchical agent) solves, and for the won games beside them; with each game's
first proposal that was not reached and, of the misses within reach, how many steps away
they were and how many episodes took no valid action.
`--examples K` prints K lost games as the paper's Appendix C prints a trace.

Writes `experiments/results/stall_trace_<preset>_seed<k>[_<tag>].{json,md}`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import common  # noqa: E402

DISTANCE_STEPS = 64  # the longest plan is 27 actions


def measure(run, task, game_keys):
    """(trace, distance [B, S], way [B, S], counts after each proposal [B, S, I]) of the
    run's agent on `task` at its own budget: `distance` the planner's steps to hold each
    proposal from its start (`steps_to_hold`), `way` those along the planner's way to the
    goal (`steps_to_subgoal`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from scope_jax.data.subgoals import shown_to_true
    from scope_jax.env import core
    from scope_jax.evaluation.games import evaluate_games
    from scope_jax.pipeline.budget import acting
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.planning.planner import prepare_plan, steps_to_hold, steps_to_subgoal
    from scope_jax.text.parse import parse_counts
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    b = run.budget
    world, tables = default_world(), default_tokenizer().tables
    models = rollout_models(run.config, rollout_width(run.config, task.commands))
    _, trace = evaluate_games(models, run.agent, world, tables, task, game_keys,
                              b.subgoal_budget, b.rollout_steps, single_games=0,
                              decomposition=b.decomposition, **acting(b))  # fmt: skip
    mapping = shown_to_true(b.decomposition, world.n_items)

    def one_game(task, tokens, counts):
        plan = prepare_plan(world, task)
        start = core.reset(world, task)

        def one(tokens, counts):
            seen, _ = parse_counts(tables, tokens)
            true = seen if mapping is None else jnp.zeros_like(seen).at[mapping].add(seen)
            state = start.replace(counts=counts.astype(start.counts.dtype), present=counts > 0)
            return (steps_to_hold(world, state, true, DISTANCE_STEPS),
                    steps_to_subgoal(world, state, true, DISTANCE_STEPS, plan))  # fmt: skip

        return jax.vmap(one)(tokens, counts)

    distance, way = jax.jit(jax.vmap(one_game))(task, trace.tokens, trace.view.counts)
    final = jnp.where(trace.final_state.present, trace.final_state.counts, 0)
    after = counts_after(trace.view.counts, final, trace.active)
    return trace, np.asarray(distance), np.asarray(way), after


def counts_after(before, final, active):
    """[B, S, I] the inventory after each proposal's episode: the next proposal's view,
    and for a game's last proposal made its final inventory (the true env keeps what an
    episode reached). `before` [B, S, I] the views, `final` [B, I], `active` [B, S]."""
    import numpy as np

    before, final = np.asarray(before), np.asarray(final)
    after = np.concatenate([before[:, 1:], final[:, None]], axis=1)
    last = np.maximum(np.asarray(active).sum(axis=1) - 1, 0)
    after[np.arange(after.shape[0]), last] = final
    return after


def fmt(x) -> str:
    return "-" if x is None else f"{x:.3f}"


KIND_LABELS = {
    "unparseable": "unparseable",
    "already_held": "already held",
    "reached": "reached",
    "missed_within_reach": "missed, the planner holds it within one episode",
    "missed_beyond_reach": "missed, the planner needs more steps than one episode",
    "missed_unmakeable": "missed, the planner cannot make it",
    "repeats_a_miss": "(flag) repeats the previous, missed proposal",
    "changed_nothing": "(flag) its episode left the inventory as it was",
    "off_the_way": "(flag) the planner's way to the goal never holds it",
}


def table(data: dict) -> str:
    from scope_jax.evaluation.reports import PROPOSAL_KINDS

    groups = data["groups"]
    names = list(groups)
    lines = [
        f"# Where the proposals of `{data['run']}` go",
        "",
        common.provenance_line(data),
        "",
        f"The run's agent ({data['decomposition']} subgoals, seed {data['seed']}) replaying "
        f"its evaluation's test games of {data['plans'][0]}-{data['plans'][1]} planner "
        f"steps ({data['games']} games, each on its evaluation key; every outcome repeats "
        f"the evaluation's), {data['subgoal_budget']} proposals a game, "
        f"{data['employee_steps']} employee steps a proposal. Each proposal made, by what "
        "became of it; a missed one by the steps the planner takes from the inventory it "
        "was proposed at until it holds the proposal, aiming at the proposal's items "
        f"(`planner.steps_to_hold`, at most {data['distance_steps']}; an upper bound on the "
        "fewest). Flags: over the parsed proposals; *the planner's way*: the planner aiming "
        "at the goal from the same inventory (`planner.steps_to_subgoal`).",
        "",
        "| proposals | " + " | ".join(f"{n} ({groups[n]['games']} games)" for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    lines.append("| made | " + " | ".join(str(groups[n]["proposals"]) for n in names) + " |")
    for kind, label in KIND_LABELS.items():
        cells = [f"{fmt(groups[n][f'{kind}_share'])} ({groups[n][kind]})" for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Each game's first proposal that did not reach a new subgoal, by kind (games):",
        "",
        "| first miss | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for kind in [k for k in PROPOSAL_KINDS if k != "reached"] + ["none"]:
        label = KIND_LABELS.get(kind, "none: every proposal reached")
        cells = [str(groups[n]["first_miss"][kind]) for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if all("within_reach_distance" in groups[n] for n in names):
        lines += [
            "",
            "The misses within reach: how many planner steps away, and how many of their "
            "episodes took no valid action at all:",
            "",
            "| misses within reach | " + " | ".join(names) + " |",
            "|---|" + "---|" * len(names),
        ]
        steps = sorted({d for n in names for d in groups[n]["within_reach_distance"]})
        for d in steps:
            cells = [str(groups[n]["within_reach_distance"].get(d, 0)) for n in names]
            lines.append(f"| {d} planner step{'s' if d != 1 else ''} away | " + " | ".join(cells)
                         + " |")  # fmt: skip
        cells = [str(groups[n]["within_reach_no_valid_action"]) for n in names]
        lines.append("| episode with no valid action | " + " | ".join(cells) + " |")
    if data.get("examples"):
        lines += ["", "## Lost games, as traces", ""]
        for example in data["examples"]:
            lines += [f"Game {example['game']} ({example['plan_length']} planner steps):", "",
                      "```", example["trace"], "```", ""]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument(
        "--versus",
        default=None,
        help="another finished run on the same test games (its outcomes only)",
    )
    parser.add_argument(
        "--plans",
        nargs=2,
        type=int,
        default=(3, 8),
        metavar=("LO", "HI"),
        help="keep the test games whose planner plan has LO..HI steps",
    )
    parser.add_argument("--examples", type=int, default=3, help="lost games printed as traces")
    parser.add_argument("--tag", default=None)
    parser.add_argument("--results", default=common.RESULTS)
    args = parser.parse_args(argv)  # fmt: skip
    started, began = common.now(), time.perf_counter()

    import jax
    import numpy as np

    from scope_jax import keys
    from scope_jax.evaluation.games import format_trace
    from scope_jax.evaluation.hierarchical import solved_string
    from scope_jax.evaluation.reports import kind_shares, plan_lengths, proposal_kinds
    from scope_jax.pipeline.evaluation import NAME, test_games
    from scope_jax.pipeline.trained import load_run
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    run = load_run(args.run)
    world, b, seed = default_world(), run.budget, run.identity["seed"]
    if b.decomposition == "noqty":
        parser.error(f"{args.run}: the {b.decomposition!r} subgoals are completed by presence, "
                     "and the planner's distance measures counts")  # fmt: skip
    task = test_games(run.dataset, world, seed, b.evaluation.test_games)
    lengths = plan_lengths(world, task)
    recorded = common.read_games(args.run, "test")
    if recorded is None:
        parser.error(f"{args.run} has no evaluation/test_games.jsonl")
    other = None
    if args.versus is not None:
        other = common.read_games(args.versus, "test")
        if other is None or other.success.shape != recorded.success.shape:
            parser.error(f"{args.versus}: no per-game test outcomes for the same "
                         f"{recorded.success.size} games")  # fmt: skip
        if other.identity != recorded.identity:
            parser.error(f"{args.versus}: its test games are not {args.run}'s")
    low, high = args.plans
    keep = np.flatnonzero((lengths >= low) & (lengths <= high))
    if keep.size == 0:
        parser.error(f"no test game has a plan of {low}-{high} steps")
    game_keys = jax.random.split(keys.key_for(seed, NAME, keys.MEASURE), lengths.size)[keep]
    task = jax.tree.map(lambda x: x[keep], task)
    trace, distance, way, after = measure(run, task, game_keys)
    got = solved_string(trace.success)
    if got != solved_string(recorded.success[keep]):
        raise SystemExit(f"{args.run}: the replay does not repeat the evaluation stage's "
                         "outcomes on the kept games, so its proposals are not the evaluated "
                         "ones")  # fmt: skip
    kinds = proposal_kinds(trace.active, trace.ok, trace.reached, trace.already_held, distance,
                           b.rollout_steps, trace.tokens, np.asarray(trace.view.counts),
                           after, way)  # fmt: skip
    success = np.asarray(trace.success).astype(bool)
    valid_steps = (np.asarray(trace.employee_valid) & np.asarray(trace.employee_active)).sum(-1)

    def shares(games):
        return kind_shares(kinds, games, distance, valid_steps)

    groups = {"lost": shares(~success)}
    if other is not None:
        groups["lost, the other run wins"] = shares(~success & other.success[keep])
    groups["won"] = shares(success)
    tokenizer = default_tokenizer()
    examples = [
        {"game": int(keep[g]), "plan_length": int(lengths[keep[g]]),
         "trace": format_trace(trace, task, int(g), tokenizer, default_book())}
        for g in np.flatnonzero(~success & (other.success[keep] if other is not None
                                            else True))[: args.examples]
    ]  # fmt: skip
    data = {
        "run": args.run,
        "versus": args.versus,
        "seed": seed,
        "decomposition": b.decomposition,
        "made_by": common.run_made_by(args.run),
        "plans": [low, high],
        "games": int(keep.size),
        "subgoal_budget": b.subgoal_budget,
        "employee_steps": b.rollout_steps,
        "distance_steps": DISTANCE_STEPS,
        "groups": groups,
        "examples": examples,
        **common.provenance(argv, started, began, run.identity["preset"]),
    }
    stem = f"stall_trace_{run.identity['preset']}_seed{seed}" + (
        f"_{args.tag}" if args.tag else "")  # fmt: skip
    common.write_results(stem, data, table(data), args.results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
