"""The paper's Table 1 (with Table 2's ADaPT rows for context), ours beside the paper's.

    python experiments/table1.py --preset cpu --seeds 0 1 2      # train what is missing
    python experiments/table1.py --preset cpu --seeds 0 --no-train   # tabulate what exists

Rows, each on the generated test split and on ADaPT's 200 games:
  * SCOPE (LLM subgoals), SCOPE hand-engineered subgoals, non-hierarchical: one pipeline
    run each (`scope-jax run --subgoals llm|hand|flat`); per seed they share one dataset,
    autoencoder and EWM (`experiments/common.py`);
  * SCOPE without manager RL: the hand run's employee (after its CEM), guided by the
    hand-engineered subgoal sequence of a validation trajectory with the game's goal;
  * the planner (the ceiling) and a random agent (the floor), same games and budgets;
  * flat PPO with and without the action mask, greedy (as every row here decodes), and
    the masked policy's sampled actions (PPO's best form), read from
    experiments/ppo_flat.py's result file when it is there (`ppo_flat_<preset>.json`).
Mean +- sample std over the seeds that finished (n is given per row; no std with one
seed); beside it, each row's success by the planner's plan length with the random agent's.
Each pairwise claim of the paper's ordering is judged by a paired bootstrap over games
(`common.paired_bootstrap`) on the rows' per-game outcomes, and so is one claim of ours
beside it (`BEYOND_PAPER`: SCOPE against flat PPO, masked and sampled, whose outcomes and
game identities `ppo_flat.py` records).  The runs combined must be one
commit on a clean tree (`--allow-mixed-commits` overrides).  Output:
experiments/results/table1_<preset>.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import NamedTuple

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

from scope_jax.evaluation.reports import PLAN_BUCKET_NAMES  # noqa: E402

ROWS = (  # (key, label, paper success)
    ("llm", "SCOPE (LLM subgoals)", 0.56),
    ("hand", "SCOPE hand-engineered subgoals", 0.58),
    ("no-manager-rl", "SCOPE without manager RL (fixed hand-engineered sequences)", 0.24),
    ("flat", "non-hierarchical", 0.28),
    ("oracle", "oracle: the planner (ceiling)", None),
    ("random", "random agent (floor)", None),
    ("ppo", "flat PPO (rejax), no action mask, greedy", None),
    ("ppo-masked", "flat PPO (rejax), with the action mask, greedy", None),
    ("ppo-masked-sampled", "flat PPO (rejax), with the action mask, sampled actions", None),
)
# row -> (experiments/ppo_flat.py's variant, its per-seed figures: greedy or sampled). The
# masked policy's sampled actions are PPO's best form in ppo_flat's own results (its argmax
# solves far fewer games), so that row is the one to compare with.
PPO_VARIANTS = {"ppo": ("plain", "per_seed"), "ppo-masked": ("masked", "per_seed"),
                "ppo-masked-sampled": ("masked", "per_seed_sampled")}  # fmt: skip
TRAINED = ("llm", "hand", "flat")
ADAPT_ROWS = (("ADaPT GPT-3.5", 0.52), ("ADaPT GPT-4o", 0.58), ("ADaPT Mistral Small 3", 0.58),
              ("ADaPT GPT-4o mini", 0.43))  # fmt: skip
SETS = ("test", "adapt")
# The paper's ordering, hand-engineered >= LLM > non-hierarchical > without manager RL,
# as pairwise claims (higher row, lower row, strict).
PAPER_ORDER = (("hand", "llm", False), ("llm", "flat", True), ("flat", "no-manager-rl", True))
# Ours, beyond the paper's: SCOPE against the flat baseline a JAX RL user tries first, PPO
# over the discrete actions in its best form (masked, sampled), on the same games.
BEYOND_PAPER = (("llm", "ppo-masked-sampled", True),)
LABELS = {"llm": "LLM", "hand": "hand", "flat": "non-hierarchical",
          "no-manager-rl": "without manager RL",
          "ppo-masked-sampled": "flat PPO (masked, sampled)"}  # fmt: skip
BASELINE_FILE = "baseline_rows.json"
BASELINE_META = ("seconds", "provenance")  # its keys that are no row


def baseline_file(root: str, preset: str, seed: int) -> str:
    """Where a seed's baseline rows are cached: beside its variants' run folders."""
    return os.path.join(os.path.dirname(common.run_folder(root, preset, seed, "llm")),
                        BASELINE_FILE)  # fmt: skip


def baseline_rows(root: str, preset: str, seed: int) -> dict:
    """{row: {set: summary}} of the rows that are no trained manager, for one seed
    (cached in the seed's folder: they are a pure function of the hand run and the seed).
    Each summary holds the per-game outcomes (`solved`, one '0'/'1' a game, the games in
    the evaluation stage's order) and the success by the planner's plan length; the file
    records the code that computed it (`provenance`)."""
    from scope_jax import keys
    from scope_jax.evaluation import baselines
    from scope_jax.evaluation.games import adapt_path, load_games
    from scope_jax.evaluation.reports import plan_lengths, success_by_plan_length
    from scope_jax.pipeline.budget import HELDOUT
    from scope_jax.pipeline.evaluation import test_games
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.pipeline.trained import load_run
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    path = baseline_file(root, preset, seed)
    if os.path.exists(path):
        with open(path) as fp:
            return json.load(fp)
    began = time.perf_counter()
    run = load_run(common.run_folder(root, preset, seed, "hand"))
    world, tables, book = default_world(), default_tokenizer().tables, default_book()
    b = run.budget
    sets = {"test": test_games(run.dataset, world, seed, b.evaluation.test_games)}
    adapt = adapt_path(b.evaluation.adapt_file)
    if adapt is not None:
        sets["adapt"] = load_games(adapt, book, world)[0]
    width = rollout_width(run.config, *(t.commands for t in sets.values()))
    models = rollout_models(run.config, width)
    sequences = baselines.sequences_by_goal(run.dataset[HELDOUT], "hand", world,
                                            b.subgoal_budget)  # fmt: skip
    key = keys.key_for(seed, "evaluation", keys.MEASURE)
    rows: dict = {"no-manager-rl": {}, "random": {}, "oracle": {}}
    for name, task in sets.items():
        lengths = plan_lengths(world, task)  # as the evaluation stage splits its games
        proposals, covered = baselines.proposals_for(task, sequences, world.n_items,
                                                     b.subgoal_budget)  # fmt: skip
        rows["no-manager-rl"][name] = baselines.fixed_sequence_success(
            models, run.agent, world, tables, task, proposals, key, b.subgoal_budget,
            b.rollout_steps,
        ) | {"games_with_a_validation_sequence": float(covered.mean())}  # fmt: skip
        rows["random"][name] = baselines.random_agent_success(
            models, world, tables, task, key, b.subgoal_budget, b.rollout_steps, lengths
        )
        rows["oracle"][name] = baselines.planner_success(
            world, task, b.subgoal_budget * b.rollout_steps
        )
        for row in ("no-manager-rl", "oracle"):
            solved = common.solved_games(rows[row][name]["solved"], path).success
            rows[row][name]["success_by_plan_length"] = success_by_plan_length(solved, lengths)
    rows["seconds"] = time.perf_counter() - began
    rows["provenance"] = dict(common.CODE_AT_START)
    with open(path, "w") as fp:
        json.dump(rows, fp, indent=2, sort_keys=True)
    return rows


def ppo_file(results: str, preset: str) -> str:
    return os.path.join(results, f"ppo_flat_{preset}.json")


def read_ppo(results: str, preset: str) -> dict | None:
    """`experiments/ppo_flat.py`'s result file for `preset` in `results`, or None: read once
    for every seed's rows, outcomes and commit."""
    path = ppo_file(results, preset)
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        return json.load(fp)


def ppo_rows(data: dict | None, seed: int, root: str, preset: str) -> dict:
    """{row: {set: summary}} of `experiments/ppo_flat.py`'s result `data` (`read_ppo`) for
    one seed, if any.

    The test cell is kept only where that seed's PPO agent was scored on this table's own
    test split of the seed (`root`'s seed-`seed` dataset): on other games it would not be
    comparable with the rows beside it. Files from before `ppo_flat.py` scored each seed on
    its own split (`test_source` one string) were scored on seed 0's alone."""
    if data is None:
        return {}
    variants = data["variants"]
    rows = {row: dict(variants[v][form][str(seed)]) for row, (v, form) in PPO_VARIANTS.items()
            if str(seed) in variants.get(v, {}).get(form, {})}  # fmt: skip
    if rows and not ppo_scored_on_own_split(data.get("test_source"), root, preset, seed):
        for row in rows.values():
            row.pop("test", None)
    return rows


def ppo_games(data: dict, path: str, seed: int, ppo: dict) -> dict:
    """{row: {set: common.Games}}: the per-game outcomes of one seed's PPO rows `ppo` (as
    `ppo_rows` keeps them from `data`, the file at `path`), each game's identity from the
    file's `game_identity` (what `common.check_same_games` compares with the pipeline rows'
    files); rows written before `ppo_flat.py` kept outcomes have none."""
    identity = data.get("game_identity", {}).get(str(seed), {})
    games: dict = {}
    for row, sets in ppo.items():
        for name, summary in sets.items():
            found = common.solved_games(summary.get("solved"), f"{path} ({row}, seed {seed}, "
                                        f"{name})", identity.get(name))  # fmt: skip
            if found is not None:
                games.setdefault(row, {})[name] = found
    return games


def unequal_test_games(ppo: dict, rows: dict) -> int | None:
    """Drops (in place) the test cell of `ppo`'s rows where they played another number of
    test games than the table's random row, and returns that number (None: none differ).
    The same split and seed select the games in the same order, so a different count is
    a different set of games."""
    want = rows.get("random", {}).get("test", {}).get("games")
    found = None
    for row in ppo.values():
        if want is not None and "test" in row and row["test"]["games"] != want:
            found = row.pop("test")["games"]
    return found


def ppo_scored_on_own_split(source, root: str, preset: str, seed: int) -> bool:
    """Whether `ppo_flat.py`'s `test_source` says seed `seed` was scored on the test split
    of `root`'s seed-`seed` dataset."""
    if isinstance(source, str) or source is None:  # older files: seed 0's split, or unknown
        return seed == 0 and isinstance(source, str) and source.startswith("the cpu pipeline")
    mine = source.get(str(seed))
    if not mine or mine.get("kind") != "pipeline" or mine.get("seed") != seed:
        return False
    own = os.path.join(common.made_in_folder(root, preset, seed, common.BASE_VARIANT), "data")
    return os.path.abspath(mine["data"]) == os.path.abspath(own)


def ppo_made_by(data: dict) -> dict:
    """{commit, dirty} of the code that made `ppo_flat.py`'s result `data` (`code`, or `git`
    in files written before `common.provenance` recorded it)."""
    return common.made_by(data.get("code") or data.get("git"))


class SeedRows(NamedTuple):
    rows: dict  # {row: {set: summary}}
    made_by: dict  # {run folder or file: {commit, dirty}}
    games: dict  # {row: {set: common.Games}}: per-game outcomes, where recorded


def seed_rows(root: str, preset: str, seed: int, train: bool, progress: bool,
              partial: bool = False) -> SeedRows | None:  # fmt: skip
    """The rows of one seed, what made them and their per-game outcomes, or None if its
    runs are not all finished. With `partial`, a seed gives the rows of its finished runs
    (the baseline rows need its `hand` run), None only when it has none."""
    from scope_jax.pipeline.run import RESULTS_FILE

    rows, made, games = {}, {}, {}
    for variant in TRAINED:
        folder = common.run_folder(root, preset, seed, variant)
        if train:
            common.variant_run(root, preset, seed, variant, progress=progress)
        results = os.path.join(folder, RESULTS_FILE)
        if not os.path.exists(results):
            if partial:
                continue
            return None
        with open(results) as fp:
            summary = json.load(fp)
        rows[variant] = summary["stages"]["evaluation"]["sets"]
        made[folder] = common.made_by(summary.get("provenance"))
        found = {name: common.read_games(folder, name) for name in rows[variant]}
        games[variant] = {name: g for name, g in found.items() if g is not None}
    if not rows:
        return None
    if partial and "hand" not in rows and not os.path.exists(baseline_file(root, preset, seed)):
        return SeedRows(rows, made, games)
    baseline = baseline_rows(root, preset, seed)
    path = baseline_file(root, preset, seed)
    made[path] = common.made_by(baseline.get("provenance"))
    for row, sets in baseline.items():
        if row in BASELINE_META:
            continue
        rows[row] = sets
        found = {name: common.solved_games(summary.get("solved"), f"{path} ({row}, {name})")
                 for name, summary in sets.items()}  # fmt: skip
        games[row] = {name: g for name, g in found.items() if g is not None}
    return SeedRows(rows, made, games)


def aggregate(per_seed: dict[int, dict]) -> dict:
    """{row: {set: {mean, std, n, values, seeds}}}: std the sample std, None with one seed."""
    table = {}
    for key, _, _ in ROWS:
        table[key] = {}
        for set_name in SETS:
            seeds = [s for s, rows in per_seed.items() if set_name in rows.get(key, {})]
            if seeds:
                values = [per_seed[s][key][set_name]["success"] for s in seeds]
                table[key][set_name] = common.spread(values) | {"seeds": seeds}
    return table


def _plan_split(summary: dict | None) -> dict | None:
    summary = summary or {}
    return ((summary.get("report") or {}).get("success_by_plan_length")
            or summary.get("success_by_plan_length"))  # fmt: skip


def _random_split(rows: dict, set_name: str, summary: dict) -> dict | None:
    """The random agent's split at the same budget on the same games: the run's own
    (`random_agent`), else the seed's random row's."""
    own = (summary.get("random_agent") or {}).get("success_by_plan_length")
    return own or _plan_split(rows.get("random", {}).get(set_name))


def by_plan_length(per_seed: dict[int, dict]) -> dict:
    """{row: {set: {bucket: {games, success, random}}}}: per bucket, the games summed over
    the seeds, the row's success and the random agent's beside it (`common.spread` over
    the seeds whose bucket holds games; None where none does)."""
    out: dict = {}
    for key, _, _ in ROWS:
        if key == "random":  # it is beside every row
            continue
        for set_name in SETS:
            cells = {b: {"games": 0, "success": [], "random": []} for b in PLAN_BUCKET_NAMES}
            for rows in per_seed.values():
                summary = rows.get(key, {}).get(set_name)
                ours = _plan_split(summary)
                if not ours:
                    continue
                random = _random_split(rows, set_name, summary) or {}
                for bucket, cell in cells.items():
                    mine = ours.get(bucket) or {}
                    cell["games"] += int(mine.get("games") or 0)
                    if mine.get("success") is not None:
                        cell["success"].append(mine["success"])
                    if (random.get(bucket) or {}).get("success") is not None:
                        cell["random"].append(random[bucket]["success"])
            if any(c["games"] for c in cells.values()):
                out.setdefault(key, {})[set_name] = {
                    b: {"games": c["games"],
                        "success": common.spread(c["success"]) if c["success"] else None,
                        "random": common.spread(c["random"]) if c["random"] else None}
                    for b, c in cells.items()
                }  # fmt: skip
    return out


def ordering(table: dict, games: dict[int, dict] | None = None,
             claims: tuple = PAPER_ORDER) -> dict:  # fmt: skip
    """{set: [claim]}: each pairwise claim of `claims` ((higher row, lower row, strict);
    by default the paper's ordering).

    `holds` says whether our means satisfy it (`>=` or `>`); `test` is the paired
    bootstrap over games (`common.paired_bootstrap`) on the per-game outcomes `games`
    ({seed: {row: {set: Games}}}) of every seed both rows have, or None (`untested` says
    why) when a row lacks them for a seed."""
    games = games or {}
    out = {}
    for set_name in SETS:
        judged = []
        for higher, lower, strict in claims:
            a, b = table.get(higher, {}).get(set_name), table.get(lower, {}).get(set_name)
            if not a or not b:
                continue
            seeds = sorted(set(a["seeds"]) & set(b["seeds"]))
            # The means over the seeds both rows have (rows can differ: --partial-seeds).
            difference = _mean_over(a, seeds) - _mean_over(b, seeds)
            missing = [f"{row} (seed {s})" for s in seeds for row in (higher, lower)
                       if set_name not in games.get(s, {}).get(row, {})]  # fmt: skip
            test = None
            if not missing:
                pairs = [(games[s][higher][set_name], games[s][lower][set_name]) for s in seeds]
                test = common.paired_bootstrap(pairs)
            judged.append({
                "higher": higher, "lower": lower, "relation": ">" if strict else ">=",
                "difference": difference,
                "holds": bool(difference > 0 if strict else difference >= 0),
                "seeds": seeds, "test": test,
                "untested": (f"no per-game outcomes: not tested ({', '.join(missing)})"
                             if missing else None),
            })  # fmt: skip
        out[set_name] = judged
    return out


def _mean_over(entry: dict, seeds) -> float:
    """The mean of an aggregated cell's values over `seeds` (of its own)."""
    values = [v for k, v in zip(entry["seeds"], entry["values"], strict=True) if k in seeds]
    return sum(values) / len(values)


PAPER_HEADING = ("The paper's ordering (hand ≥ LLM > non-hierarchical > without manager RL), "
                 "each claim on our means over the seeds both its rows have and by the test "
                 "below:")  # fmt: skip
BEYOND_HEADING = ("Beyond the paper: SCOPE against flat PPO in its best form, on the same "
                  "games, by the test above:")  # fmt: skip


def _ordering_lines(order: dict, seeds: list[int] | None = None,
                    heading: str = PAPER_HEADING, test_text: bool = True) -> list[str]:  # fmt: skip
    lines = ["", heading, ""]
    for set_name, claims in order.items():
        lines.append(f"- {set_name}:" + ("" if claims else " not measured"))
        for c in claims:
            relation = {">=": "≥", ">": ">"}[c["relation"]]
            test = common.claim_text(c["test"], c["untested"] or "not tested")
            fewer = seeds is not None and c["seeds"] != sorted(seeds)
            over = f", seed{'s' if len(c['seeds']) > 1 else ''} " + ", ".join(
                map(str, c["seeds"])) if fewer else ""  # fmt: skip
            lines.append(f"  - {LABELS[c['higher']]} {relation} {LABELS[c['lower']]}: "
                         f"{'holds' if c['holds'] else 'does not hold'} on the means "
                         f"({c['difference']:+.3f}{over}); bootstrap: {test}")  # fmt: skip
    if test_text:
        lines += ["", common.bootstrap_description()]
    return lines


def _cell(entry) -> str:
    return common.spread_text(entry) if entry else "-"


def _split_lines(split: dict) -> list[str]:
    labels = {key: label for key, label, _ in ROWS}
    lines = []
    for set_name in SETS:
        rows = [(key, split[key][set_name]) for key, _, _ in ROWS
                if set_name in split.get(key, {})]  # fmt: skip
        if not rows:
            continue
        lines += ["", f"Success by the planner's plan length, {set_name} (mean over the seeds; "
                      "ours / the random agent at the same budget on the same games):", "",
                  "| setting | " + " | ".join(f"{b} steps" for b in PLAN_BUCKET_NAMES) + " |",
                  "|---|" + "---|" * len(PLAN_BUCKET_NAMES),
                  "| games (summed over the seeds) | " + " | ".join(
                      str(rows[0][1][b]["games"]) for b in PLAN_BUCKET_NAMES) + " |"]  # fmt: skip

        def mean(entry):
            return "-" if entry is None else f"{entry['mean']:.3f}"

        most = max(_seeds_in(cells) for _, cells in rows)
        for key, cells in rows:
            n = _seeds_in(cells)  # a row over fewer seeds than the others says so
            label = labels[key] + ("" if n == most else f" (n={n})")
            lines.append(f"| {label} | " + " | ".join(
                f"{mean(cells[b]['success'])} / {mean(cells[b]['random'])}"
                for b in PLAN_BUCKET_NAMES) + " |")  # fmt: skip
    return lines


def _seeds_in(cells: dict) -> int:
    """The seeds a row's plan-length cells are over (the most of any bucket)."""
    return max((c["success"] or {}).get("n", 0) for c in cells.values())


def markdown(table: dict, preset: str, seeds: list[int], meta: dict, order: dict | None = None,
             split: dict | None = None, runs: dict | None = None,
             beyond: dict | None = None) -> str:  # fmt: skip
    lines = [
        f"# Table 1, `{preset}` preset: ultimate success (seeds {', '.join(map(str, seeds))})",
        "",
        "Mean ± sample std (ddof=1) over the seeds, n seeds; no std with one seed.",
        "",
        "| setting | ours, test split | ours, ADaPT 200 | paper |",
        "|---|---|---|---|",
    ]
    for key, label, paper in ROWS:
        row = table.get(key, {})
        lines.append(f"| {label} | {_cell(row.get('test'))} | {_cell(row.get('adapt'))} | "
                     f"{'-' if paper is None else paper} |")  # fmt: skip
    for label, paper in ADAPT_ROWS:
        lines.append(f"| {label} (paper's Table 2) | - | - | {paper} |")
    lines += _split_lines(split or {})
    lines += _ordering_lines(ordering(table) if order is None else order, seeds)
    if beyond is not None and any(beyond.values()):
        lines += _ordering_lines(beyond, seeds, BEYOND_HEADING, test_text=False)
    if runs is not None:
        lines += ["", common.commits_line(runs)]
    lines += ["", common.provenance_line(meta)]
    return "\n".join(lines)


def _without_solved(tree):
    """The tree without its per-game strings (the result file keeps the summaries)."""
    if isinstance(tree, dict):
        return {k: _without_solved(v) for k, v in tree.items() if k != "solved"}
    return tree


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=("smoke", "quick", "cpu", "paper"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--root", default=common.DEFAULT_ROOT, help="where the runs live")
    parser.add_argument(
        "--no-train", action="store_true", help="tabulate the finished seeds only; train nothing"
    )
    parser.add_argument("--results", default=common.RESULTS, help="where the table goes")
    parser.add_argument("--quiet", action="store_true")
    common.add_mixed_commits_flag(parser)
    parser.add_argument("--partial-seeds", action="store_true",
                        help="with --no-train: a seed missing some runs gives the rows it has "
                             "(each cell says its n; a claim is tested on the seeds both of "
                             "its rows have)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.partial_seeds and not args.no_train:
        parser.error("--partial-seeds tabulates what exists: use it with --no-train")
    began, started = time.perf_counter(), common.now()
    common.enable_compilation_cache(args.root)
    per_seed, made, games = {}, {}, {}
    ppo_path = ppo_file(args.results, args.preset)
    ppo_data = read_ppo(args.results, args.preset)
    for seed in args.seeds:
        found = seed_rows(args.root, args.preset, seed, not args.no_train, not args.quiet,
                          partial=args.partial_seeds)  # fmt: skip
        if found is None:
            print(f"seed {seed}: runs not finished, left out", file=sys.stderr)
            continue
        lacking = [v for v in TRAINED if v not in found.rows]
        if lacking:
            print(f"seed {seed}: no finished {', '.join(lacking)} run: its rows left out",
                  file=sys.stderr)  # fmt: skip
        ppo = ppo_rows(ppo_data, seed, args.root, args.preset)
        unequal = unequal_test_games(ppo, found.rows)
        if unequal:
            print(f"seed {seed}: the PPO rows' test cell left out: they played {unequal} "
                  "test games where the rows beside them played "
                  f"{found.rows['random']['test']['games']}", file=sys.stderr)  # fmt: skip
        per_seed[seed] = found.rows | ppo
        made |= found.made_by
        if ppo:
            made[ppo_path] = ppo_made_by(ppo_data)
            if any("test" not in r for r in ppo.values()):
                print(f"seed {seed}: the PPO rows' test cell left out: {ppo_path} did not score "
                      f"seed {seed} on this table's test split (rerun "
                      "experiments/ppo_flat.py with this --root)", file=sys.stderr)  # fmt: skip
        games[seed] = found.games | (ppo_games(ppo_data, ppo_path, seed, ppo) if ppo else {})
    if not per_seed:
        print("no seed has finished runs: nothing to tabulate", file=sys.stderr)
        return 1
    table = aggregate(per_seed)
    try:
        runs = common.check_commits(made, args.allow_mixed_commits)
        order = ordering(table, games)
        beyond = ordering(table, games, BEYOND_PAPER)
    except common.RefusedError as error:
        print(f"table1: {error}", file=sys.stderr)
        return 2
    split = by_plan_length(per_seed)
    meta = common.provenance(argv, started, began, args.preset)
    seeds = sorted(per_seed)
    paper = {k: p for k, _, p in ROWS}
    data = {"preset": args.preset, "seeds": seeds, "table": table,
            "per_seed": _without_solved(per_seed), "paper": paper,
            "paper_adapt": dict(ADAPT_ROWS), "ordering": order,
            "ordering_beyond_paper": beyond, "by_plan_length": split,
            **runs, **meta}  # fmt: skip
    table_md = markdown(table, args.preset, seeds, meta, order, split, runs, beyond)
    common.write_results(f"table1_{args.preset}", data, table_md, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
