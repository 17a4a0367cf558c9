"""How much the manager's CEM could find: best-of-K of its own rollouts beside the greedy manager.

    python experiments/manager_headroom.py --run runs/cpu-llm-seed0 --k 16

Why: every manager-CEM variant tried (`manager_rl.py`) left held-out success where it was
or lowered it. The CEM can only raise the probability of what its rollouts already do: a
success it learns from is an episode of the sampled, exploring manager. So before asking
how the CEM learns, this asks what there is to learn. For each game of a set the greedy
manager (no exploration, the evaluation's policy) plays once, and the CEM's rollout
manager (the manager_cem stage's options: sampled proposals, its exploration rate) plays
K times on keys of its own; a game is *improvable* when the greedy manager fails it and
at least one of the K rollouts solves it. Improvable games are the only new information a
success-filtered CEM gets; their share bounds the lift it can give on that set, and the
best-of-k curve says how many rollouts a game needs before one is found.

Sets: `heldout` (the stage's held-out games, from empty inventories, as evaluated),
`train` (the stage's own train starts: Φ0 states or train tasks, as its preset says) and
`train_tasks` (train tasks from empty inventories, the `tasks` starts).
Worlds: `mwm` (the MWM the stage learns in) and `true_env` (the same rollouts stepping the
true env's rules: `CEMConfig.world_model = "true_env"`, which keeps what an unreached
subgoal's episode did, as the world does; before commit d573aa9 it applied the MWM's
revert there too). The greedy episode in the true env plays the evaluation's game (tested
on the same keys); the evaluation's own figure (`hierarchical_success`, its own keys) is
given beside it on the held-out set. The manager is the imitation manager (the stage's start),
unless `--stage manager_cem`. Writes
`experiments/results/manager_headroom_<preset>_seed<k>[_tag].{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import common
import employee_rl
import manager_rl
import numpy as np

SETS = ("heldout", "train", "train_tasks")
WORLDS = ("mwm", "true_env")
STAGES = ("manager", "manager_cem")  # which manager plays: the imitation one, or after CEM


def best_of(success: np.ndarray, ks) -> dict[str, float]:
    """Share of games (rows of `success`, [G, K] bool) solved by at least one of their
    first k rollouts, for each k in `ks` (k <= K)."""
    success = np.asarray(success, bool)
    return {str(k): float(np.any(success[:, :k], axis=1).mean()) for k in ks}


def headroom(greedy: np.ndarray, sampled: np.ndarray, ks) -> dict:
    """The figures of one set and world: greedy [G] and sampled [G, K] outcomes."""
    greedy, sampled = np.asarray(greedy, bool), np.asarray(sampled, bool)
    any_sampled = sampled.any(axis=1)
    return {
        "games": int(greedy.shape[0]),
        "greedy": float(greedy.mean()),
        "sampled_mean": float(sampled.mean()),
        "best_of": best_of(sampled, ks),
        # Greedy fails, a rollout solves it: what a success filter could teach anew.
        "improvable": float((~greedy & any_sampled).mean()),
        # Greedy solves it, no rollout does: where learning from rollouts can only harm.
        "greedy_only": float((greedy & ~any_sampled).mean()),
        # Per game, in the set's order: two calls on the same games (another stage's
        # manager, say) then pair game by game (`paired_rollouts`), not only by their means.
        "per_game": {
            "greedy": greedy.astype(int).tolist(),
            "rollouts_solved": sampled.sum(axis=1).astype(int).tolist(),
        },  # fmt: skip
    }


def paired_rollouts(before: dict, after: dict) -> dict:
    """Two rows' rollout managers on the same games (each row's `per_game`, e.g. the
    imitation manager's and the manager after CEM): the change in the rollouts' mean
    success, and the exact two-sided sign test over the games whose count of solving
    rollouts differs (won: more of its rollouts solve it after)."""
    a = np.asarray(before["per_game"]["rollouts_solved"])
    b = np.asarray(after["per_game"]["rollouts_solved"])
    if a.shape != b.shape:
        raise ValueError(f"the rows hold {a.size} and {b.size} games: not the same games")
    return {"games": int(a.size), "change": after["sampled_mean"] - before["sampled_mean"],
            **manager_rl.sign_test_of_counts(int((b > a).sum()), int((b < a).sum()))}  # fmt: skip


def repeats_row(greedy_repeats: np.ndarray, sampled: np.ndarray, ks) -> dict:
    """What the greedy manager finds on its own when replayed on other keys ([G, K]: the
    employee's sampled retries and the redrawn proposals are the only randomness), and
    what the rollouts find that none of those replays does: the share of the improvable
    games a different *manager* decision, not the employee's luck, is needed for."""
    repeats, sampled = np.asarray(greedy_repeats, bool), np.asarray(sampled, bool)
    return {
        "greedy_best_of": best_of(repeats, ks),
        "improvable_beyond_greedy_repeats": float((~repeats.any(1) & sampled.any(1)).mean()),
    }


def made_with(folder: str, employee_variant: str | None, manager_variant: str | None):
    """The budget a run folder's stages were made with, when a variant of
    `employee_rl.py` (its employee_cem) or of `manager_rl.py` (its manager_cem) made them,
    composed as those scripts compose them; None (the preset's own) when neither did."""
    if employee_variant is None and manager_variant is None:
        return None
    from scope_jax.pipeline.run import read_run, run_budget

    identity = read_run(folder)
    if identity is None:
        raise SystemExit(f"{folder} holds no run (run.json)")
    budget = run_budget(identity["preset"], identity["subgoals"])
    if employee_variant is not None:
        budget = employee_rl.variant_budget(budget, employee_variant)
    if manager_variant is not None:
        budget = manager_rl.variant_budget(budget, manager_variant)
    return budget


def powers_of_two(k: int) -> list[int]:
    ks, j = [], 1
    while j < k:
        ks.append(j)
        j *= 2
    return ks + [k]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a finished `scope-jax run` folder")
    parser.add_argument("--k", type=int, default=16, help="rollouts of the CEM's manager a game")
    parser.add_argument("--games", type=int, default=256, help="games (starts) of each set")
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=WORLDS)
    parser.add_argument("--stage", default="manager", choices=STAGES,
                        help="the manager that plays: the imitation stage's (the CEM's "
                             "start) or the manager_cem stage's")  # fmt: skip
    parser.add_argument("--manager-variant", default=None, choices=sorted(manager_rl.VARIANTS),
                        metavar="V",
                        help="the run is a folder of manager_rl.py's variant V (its manager_cem "
                             "made with V's options, which its rollouts here use too)")  # fmt: skip
    parser.add_argument("--employee-cem", default=None, choices=sorted(employee_rl.VARIANTS),
                        metavar="V",
                        help="the run's employee comes from employee_rl.py's variant V (as "
                             "manager_rl.py --employee-cem V: the budget its stages were "
                             "made with)")  # fmt: skip
    parser.add_argument("--greedy-repeats", action="store_true",
                        help="also replay the greedy manager K times a game on other keys "
                             "(the manager's improvable games vs employee luck)")  # fmt: skip
    parser.add_argument("--chunk", type=int, default=256, help="episodes per compiled call")
    parser.add_argument("--tag", default="")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.k < 1 or args.games < 1 or args.chunk < 1:
        parser.error("--k, --games and --chunk must be >= 1")
    import jax

    from scope_jax import keys
    from scope_jax.agents import cem
    from scope_jax.data.subgoals import shown_to_true
    from scope_jax.pipeline import manager_cem as stage
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.pipeline.starts import heldout_games, hierarchical_success, split_tasks

    started, began = common.now(), time.perf_counter()
    budget = made_with(args.run, args.employee_cem, args.manager_variant)
    loaded = common.load_agent(args.run, args.games, args.stage, budget)
    run, budget, world, tables = loaded.run, loaded.budget, loaded.world, loaded.tables
    agent, ctx, seed = loaded.agent, loaded.ctx, run.identity["seed"]
    train = stage.train_starts(ctx, world, budget)
    take = np.arange(min(args.games, int(train.goal.shape[0])))
    sets = {"heldout": heldout_games(run.dataset, world, seed, budget),
            "train": jax.tree.map(lambda x: x[take], train),
            "train_tasks": split_tasks(run.dataset, "train", world, args.games,
                                       ctx.seed_for("manager_headroom"))}  # fmt: skip
    width = rollout_width(run.config, *(sets[s].commands for s in SETS))
    models = rollout_models(run.config, width)
    mapping = shown_to_true(budget.decomposition, world.n_items)
    config = stage.cem_config(budget, {"ewm": loaded.outputs["ewm"]})
    base_key = ctx.key_for("manager_headroom", keys.MEASURE)

    def greedy_episodes(config):
        """The greedy manager without exploration: `cem.greedy_manager_episodes`."""
        return jax.jit(lambda keys_, starts: cem.greedy_manager_episodes(
            models, world, tables, config, agent, keys_, starts, mapping).success)  # fmt: skip

    def sampled_episodes(config):
        """The CEM's rollout manager (the stage's decoding, exploration on)."""

        def one(key, start):
            return cem.manager_episode(models, world, tables, config, agent, key, start,
                                       mapping, greedy_manager=config.greedy_rollout_manager
                                       ).success  # fmt: skip

        return jax.jit(jax.vmap(one))

    def play(run_fn, key, starts, repeats):
        """[G, repeats] outcomes, `repeats` episodes a start on keys of their own."""
        n = int(starts.goal.shape[0])
        index = np.repeat(np.arange(n), repeats)
        # Every call the same shape (the tail padded with repeats of game 0, dropped after),
        # so each world's two episode programs compile once.
        padded = -(-index.size // args.chunk) * args.chunk
        index = np.concatenate([index, np.zeros(padded - index.size, index.dtype)])
        keys_ = jax.random.split(key, padded)
        out = []
        for lo in range(0, padded, args.chunk):
            part = index[lo : lo + args.chunk]
            batch = jax.tree.map(lambda x, part=part: x[part], starts)
            out.append(np.asarray(run_fn(keys_[lo : lo + args.chunk], batch)))
        return np.concatenate(out)[: n * repeats].reshape(n, repeats)

    ks = powers_of_two(args.k)
    stem = f"manager_headroom_{run.identity['preset']}_seed{seed}" + (
        f"_{args.tag}" if args.tag else ""
    )

    def save(rows, complete: bool):
        meta = common.provenance(argv, started, began)
        data = {**meta, "run": run.identity, "folder": args.run, "stage": args.stage,
                "k": args.k, "games": args.games, "train_starts": budget.manager_cem.starts,
                "exploration": config.exploration,
                "greedy_rollout_manager": config.greedy_rollout_manager, "rows": rows,
                "complete": complete}  # fmt: skip
        common.write_results(stem, data, table(data), common.RESULTS)

    rows = {}
    for world_name in args.worlds:
        world_config = config
        if world_name == "true_env":
            world_config = dataclasses.replace(config, world_model="true_env")
        greedy_fn = greedy_episodes(world_config)
        sampled_fn = sampled_episodes(world_config)
        for set_name in args.sets:
            starts = sets[set_name]
            k_set = jax.random.fold_in(base_key, SETS.index(set_name))
            k_greedy, k_sampled = jax.random.split(k_set)
            greedy = play(greedy_fn, k_greedy, starts, 1)[:, 0]
            sampled = play(sampled_fn, k_sampled, starts, args.k)
            row = headroom(greedy, sampled, ks)
            if args.greedy_repeats:
                k_repeats = jax.random.fold_in(k_set, len(SETS))
                row |= repeats_row(play(greedy_fn, k_repeats, starts, args.k), sampled, ks)
            if world_name == "true_env" and set_name == "heldout":
                evaluation = hierarchical_success(models, agent, world, tables, starts,
                                                  ctx.key_for(stage.NAME, keys.MEASURE),
                                                  budget)  # fmt: skip
                row["evaluation_greedy"] = evaluation["success"]
            rows[f"{set_name}/{world_name}"] = row
            # Written after every row, so an interrupted call keeps what it measured.
            save(rows, complete=len(rows) == len(args.worlds) * len(args.sets))
            if not args.quiet:
                print(set_name, world_name, {k: v for k, v in row.items()}, flush=True)
    return 0


def table(data: dict) -> str:
    ks = list(next(iter(data["rows"].values()))["best_of"]) if data["rows"] else []
    lines = [
        common.provenance_line(data),
        "",
        f"Greedy manager (once a game) beside the manager CEM's rollout manager ({data['k']} "
        f"rollouts a game: sampled proposals, exploration {data['exploration']:g}) on "
        f"`{data['folder']}`, the `{data['stage']}` stage's manager, the CEM's frozen "
        f"employee; train starts: {data['train_starts']}. Improvable: the greedy manager "
        "fails, a rollout solves it; greedy only: the greedy manager solves it, no rollout "
        "does.",
        "",
        "| set / world | games | greedy | rollouts' mean | "
        + " | ".join(f"best of {k}" for k in ks)
        + " | improvable | greedy only |",
        "|---|---|---|---|" + "---|" * len(ks) + "---|---|",
    ]
    for name, row in data["rows"].items():
        greedy = f"{row['greedy']:.3f}"
        if "evaluation_greedy" in row:
            greedy += f" (evaluation {row['evaluation_greedy']:.3f})"
        lines.append(
            f"| {name} | {row['games']} | {greedy} | {row['sampled_mean']:.3f} | "
            + " | ".join(f"{row['best_of'][k]:.3f}" for k in ks)
            + f" | {row['improvable']:.3f} | {row['greedy_only']:.3f} |"
        )
    repeated = {name: row for name, row in data["rows"].items() if "greedy_best_of" in row}
    if repeated:
        lines += [
            "",
            f"The greedy manager replayed {data['k']} times a game on other keys (its "
            "employee's sampled retries and redrawn proposals the only randomness); "
            "improvable beyond them: some rollout solves the game, no greedy replay does.",
            "",
            "| set / world | " + " | ".join(f"greedy best of {k}" for k in ks)
            + " | improvable | improvable beyond the greedy replays |",
            "|---|" + "---|" * len(ks) + "---|---|",
        ]  # fmt: skip
        for name, row in repeated.items():
            lines.append(f"| {name} | " + " | ".join(f"{row['greedy_best_of'][k]:.3f}" for k in ks)
                         + f" | {row['improvable']:.3f} | "
                         f"{row['improvable_beyond_greedy_repeats']:.3f} |")  # fmt: skip
    if not data.get("complete", True):
        lines += ["", "Partial: the call ended (or was stopped) before its other set / world rows."]
    lines += [
        "",
        "Each rollout and the greedy episode on keys of their own; the true env rows step the "
        "true env's rules in the CEM's own rollout code (the evaluation's figure for the "
        "same held-out games, on its own keys, in brackets).",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
