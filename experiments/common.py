"""What the experiment scripts share: the run folders of the variants, one dataset,
autoencoder and EWM per (preset, seed) for all of them, and the result files.

    <root>/<preset>/seed<k>/llm/          the first variant run: builds the dataset with
                                          every decomposition of `DATASET_SUBGOALS` and
                                          trains the autoencoder and the EWM
    <root>/<preset>/seed<k>/<variant>/    every other variant: `data`, `autoencoder` and
                                          `ewm` are links to the llm run's (`run.link_shared`)

The decomposition is the only thing that differs between the variants' runs, so the table
costs one autoencoder and one EWM per seed, not one per row.

What keeps a tabulation honest, shared by `table1.py` and `subgoal_quality.py`:

* `provenance` / `write_results`: every result file records the commit and tree state of
  the code that tabulated it, the date, the preset in full and the wall time, and its
  table ends with a line naming that commit;
* `check_commits`: the runs a table combines must come from one commit on a clean tree
  (`--allow-mixed-commits` overrides, and the result then says so);
* `spread`: the sample std (ddof=1) over seeds, None with one seed;
* `paired_bootstrap`: the stated test that judges each ordering claim, on the per-game
  outcomes of two rows (`Games`) measured on the same games.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shlex
import shutil
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
DEFAULT_ROOT = "runs/experiments"
# Every decomposition an experiment trains on: one dataset holds them all.
DATASET_SUBGOALS = ("llm", "hand", "flat", "noqty", "remap-0.25", "remap-0.5", "remap-1.0")
BASE_VARIANT = "llm"


def _code_at_start() -> dict:
    from scope_jax.provenance import code_version

    return dict(code_version())


# The commit and tree state of the code when the script started (this module is imported
# first): a commit made while a long script runs does not relabel what it writes.
CODE_AT_START = _code_at_start()


def enable_compilation_cache(root: str) -> None:
    """A persistent XLA cache under `root`: the variants compile the same programs, and a
    cached executable is the same program (results unchanged, compile time saved)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", os.path.abspath(os.path.join(root, "xla")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def run_folder(root: str, preset: str, seed: int, variant: str) -> str:
    return os.path.join(root, preset, f"seed{seed}", variant)


ARCHIVE_MANIFEST = "archive.json"  # experiments/archive_runs.py's record of an archive


def made_in_folder(root: str, preset: str, seed: int, variant: str) -> str:
    """The folder a run was made in: where `experiments/archive_runs.py` copied it from
    when `root` is such an archive (its files name the folders they were made in, as
    `ppo_flat.py`'s `test_source` does), else the run folder itself."""
    folder = run_folder(root, preset, seed, variant)
    manifest = os.path.join(root, ARCHIVE_MANIFEST)
    if os.path.exists(manifest):
        with open(manifest) as fp:
            runs = json.load(fp).get("runs", {})
        made = runs.get(os.path.relpath(folder, root), {}).get("from")
        if made:
            return made
    return folder


def variant_run(root: str, preset: str, seed: int, variant: str, progress: bool = True,
                resume: bool = True) -> dict:  # fmt: skip
    """The finished pipeline run of one decomposition (trained here unless already done)."""
    if variant != BASE_VARIANT:
        variant_run(root, preset, seed, BASE_VARIANT, progress, resume)
    return variant_pipeline(root, preset, seed, variant, progress, resume)


def variant_pipeline(root: str, preset: str, seed: int, variant: str, progress: bool = True,
                     resume: bool = True) -> dict:  # fmt: skip
    """The pipeline call of one decomposition's run: every dataset decomposition, and a
    variant other than the base linking the base run's shared stages (which must exist)."""
    from scope_jax.pipeline.run import run_pipeline

    base = run_folder(root, preset, seed, BASE_VARIANT)
    return run_pipeline(
        preset, run_folder(root, preset, seed, variant), seed, variant, resume=resume,
        progress=progress, dataset_subgoals=DATASET_SUBGOALS,
        share_from=None if variant == BASE_VARIANT else base,
    )  # fmt: skip


def linked_folder(run: str, suffix: str, parts) -> str:
    """`<run>-<suffix>`: a run folder whose `parts` (the data, finished stages) are links to
    `run`'s and whose run.json is a copy of it, so that redoing one stage there trains that
    stage alone. Calling it again changes nothing."""
    from scope_jax.pipeline.run import RUN_FILE

    out = f"{run.rstrip('/')}-{suffix}"
    os.makedirs(out, exist_ok=True)
    for part in parts:
        target = os.path.join(out, part)
        if not os.path.lexists(target):
            os.symlink(os.path.relpath(os.path.realpath(os.path.join(run, part)), out), target)
    if not os.path.exists(os.path.join(out, RUN_FILE)):
        shutil.copyfile(os.path.join(run, RUN_FILE), os.path.join(out, RUN_FILE))
    return out


@dataclasses.dataclass(frozen=True)
class LoadedAgent:
    """A finished run's agent, as its manager stages used it (see `load_agent`)."""

    run: object  # pipeline.trained's loaded run: identity, budget, config, dataset, folder
    budget: object  # the run's budget, the manager CEM's `eval_games` set to `games`
    world: object
    tables: object
    outputs: dict  # stage name -> the stage's outputs
    agent: object  # AgentParams: the CEM's employee, the named stage's manager
    ctx: object  # the run's own stage context: the seeds and keys its stages drew from


def load_agent(folder: str, games: int, manager_stage: str = "manager",
               budget=None) -> LoadedAgent:  # fmt: skip
    """The agent of the run in `folder` with the employee after its CEM and the manager
    of `manager_stage` ("manager": the imitation one, the manager CEM's start; or
    "manager_cem"), on the run's own world, tokenizer and stage context. `budget`: the one
    the folder's stages were made with, where not its preset's (`trained.load_run`)."""
    from scope_jax.pipeline.graph import Context
    from scope_jax.pipeline.setup import agent_params
    from scope_jax.pipeline.trained import load_run, stage_outputs
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    run = load_run(folder, budget)
    budget = dataclasses.replace(
        run.budget, manager_cem=dataclasses.replace(run.budget.manager_cem, eval_games=games)
    )
    needed = ("autoencoder", "latents", "ewm", "employee_cem", manager_stage)
    outputs = {name: stage_outputs(run, name) for name in needed}
    agent = agent_params(outputs["autoencoder"], outputs["ewm"]["params"], outputs["latents"],
                         employee=outputs["employee_cem"],
                         manager=outputs[manager_stage])  # fmt: skip
    ctx = Context(run.config, run.dataset, run.folder, run.identity["seed"], progress=False)
    return LoadedAgent(run=run, budget=budget, world=default_world(),
                       tables=default_tokenizer().tables, outputs=outputs, agent=agent,
                       ctx=ctx)  # fmt: skip


def provenance(argv, started: str, began: float, preset: str | None = None) -> dict:
    """What a result file records of its making: the command, the date it started, the wall
    time, the machine, the package versions, the commit and tree state of the tabulating
    code when the script started (`code`, `CODE_AT_START`) and the preset in full
    (`preset_full`; None for a script whose presets are its own)."""
    import time

    from scope_jax.presets import get_preset, preset_dict
    from scope_jax.provenance import machine_line, package_versions

    return {
        "command": "python " + " ".join(map(shlex.quote, [sys.argv[0], *(argv or sys.argv[1:])])),
        "started": started,
        "wall_s": time.perf_counter() - began,
        "machine": machine_line(),
        "code": dict(CODE_AT_START),
        # Training's numbers move with these (None: not installed).
        "packages": package_versions(),
        "preset_full": None if preset is None else preset_dict(get_preset(preset)),
    }  # fmt: skip


def provenance_line(meta: dict) -> str:
    """The command, the machine, the wall time: the line before a table's commit line."""
    return (f"Command: `{meta['command']}`; {meta['machine']}; wall time of this call "
            f"{meta['wall_s'] / 60:.1f} min.")  # fmt: skip


def commit_line(code: dict) -> str:
    """The closing line of every results table: the commit of the code that tabulated it."""
    return f"Tabulated by the code of commit {commit_label(code)}."


def now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# What every result file of `write_results` must record (`provenance` gives them all).
RECORDED = ("code", "started", "wall_s", "preset_full")


def write_results(stem: str, data: dict, table: str, results: str = RESULTS) -> None:
    """`<results>/<stem>.json` (the numbers) and `.md` (the table, ending with the line
    naming the tabulating code's commit), and the table printed."""
    missing = [k for k in RECORDED if k not in data]
    if missing:
        raise ValueError(f"{stem}: a result file must record {', '.join(missing)} "
                         "(common.provenance gives them)")  # fmt: skip
    table = table.rstrip("\n") + "\n\n" + commit_line(data["code"])
    os.makedirs(results, exist_ok=True)
    path = os.path.join(results, stem)
    with open(path + ".json", "w") as fp:
        json.dump(data, fp, indent=2, sort_keys=True, default=float)
        fp.write("\n")
    with open(path + ".md", "w") as fp:
        fp.write(table + "\n")
    print(table)
    print(f"\nwritten: {path}.json, {path}.md")


# -- which code made the runs a table combines ---------------------------------------------

UNKNOWN_COMMIT = "unknown commit"
MIXED_FLAG = "--allow-mixed-commits"


class RefusedError(Exception):
    """A tabulation refused: the runs or rows it would combine do not belong together."""


def add_variant_arguments(parser, variants, run_help: str, base_rows_alone: bool = False) -> None:
    """The arguments every "one stage redone on a finished run" script takes: the run, the
    variants (of `variants`), a tag for the result files, where they go, quiet.

    `base_rows_alone`: the script's rows of the run itself are a result without any
    variant, so `--variants` may be left out (none redone)."""
    parser.add_argument("--run", required=True, help=run_help)
    if base_rows_alone:
        parser.add_argument("--variants", nargs="*", default=[], choices=sorted(variants),
                            help="the stage redone these ways beside the run's own rows "
                            "(default: none)")  # fmt: skip
    else:
        parser.add_argument("--variants", nargs="+", required=True, choices=sorted(variants))
    parser.add_argument("--tag", default="", help="appended to the result files' name")
    parser.add_argument("--results", default=RESULTS)
    parser.add_argument("--quiet", action="store_true")


def add_mixed_commits_flag(parser) -> None:
    parser.add_argument(MIXED_FLAG, action="store_true",
                        help="combine runs made by different commits, by a dirty tree, or "
                        "by an unknown commit (older runs record none); the result says "
                        "so")  # fmt: skip


def made_by(record) -> dict:
    """{commit, dirty} of a provenance record (a results.json's "provenance", a result
    file's "code"); None for both when there is no record (older runs)."""
    record = record if isinstance(record, dict) else {}
    return {"commit": record.get("commit"), "dirty": record.get("dirty")}


def run_made_by(folder: str) -> dict:
    """{commit, dirty} of the pipeline run in `folder` (its results.json's "provenance";
    None for both when it records none)."""
    from scope_jax.pipeline.run import RESULTS_FILE

    path = os.path.join(folder, RESULTS_FILE)
    if not os.path.exists(path):
        return made_by(None)
    with open(path) as fp:
        return made_by(json.load(fp).get("provenance"))


def commit_label(entry: dict) -> str:
    if not entry.get("commit"):
        return UNKNOWN_COMMIT
    tree = {False: "clean tree", True: "dirty tree"}.get(entry.get("dirty"), "tree state unknown")
    return f"{entry['commit']} ({tree})"


def check_commits(runs: dict[str, dict], allow: bool) -> dict:
    """The record of what made the runs (`{folder or file: made_by}`) a table combines.

    They must be one known commit on a clean tree; otherwise a `RefusedError` naming each
    run and its commit / tree state, unless `allow` (`--allow-mixed-commits`), and then the
    record says they were mixed."""
    commits = sorted({r["commit"] or UNKNOWN_COMMIT for r in runs.values()})
    one = (len(commits) == 1 and commits[0] != UNKNOWN_COMMIT
           and all(r["dirty"] is False for r in runs.values()))  # fmt: skip
    if not one and not allow:
        lines = "".join(f"\n  {name}: {commit_label(r)}" for name, r in sorted(runs.items()))
        raise RefusedError(
            "refusing to combine runs that are not all one commit on a clean tree (pass "
            f"{MIXED_FLAG} to combine them anyway; the result will record it):{lines}"
        )
    return {"run_commits": commits, "runs_made_by": dict(sorted(runs.items())),
            "mixed_commits": not one, "allow_mixed_commits": bool(allow)}  # fmt: skip


def commits_line(record: dict) -> str:
    """One markdown line saying which commits made the runs of a table."""
    commits = ", ".join(f"`{c}`" for c in record["run_commits"])
    if not record["mixed_commits"]:
        return f"Runs: all made by commit {commits} on a clean tree."
    return (f"Runs: **mixed** ({MIXED_FLAG}): commits {commits}; per run in the JSON "
            "(`runs_made_by`).")  # fmt: skip


# -- spread over seeds -----------------------------------------------------------------------


def spread(values) -> dict:
    """{mean, std, n, values}: std is the sample std (ddof=1), None with one value."""
    values = [float(v) for v in values]
    std = float(np.std(values, ddof=1)) if len(values) > 1 else None
    return {"mean": float(np.mean(values)), "std": std, "n": len(values), "values": values}


def spread_text(entry: dict) -> str:
    """'0.420 ± 0.028 (n=2)', or '0.420 (n=1)' with no std."""
    std = "" if entry.get("std") is None else f" ± {entry['std']:.3f}"
    return f"{entry['mean']:.3f}{std} (n={entry['n']})"


# -- per-game outcomes and the paired bootstrap ----------------------------------------------

# The fields of a per-game row that say which game it is (those a row has: the test split's
# rows have only their index, ADaPT's also their id, seed, goal and line).
GAME_IDENTITY = ("game", "id", "seed", "goal", "line")


@dataclasses.dataclass(frozen=True)
class Games:
    """One row's per-game outcomes on one set, in game order."""

    source: str  # where they were read
    success: np.ndarray  # [G] bool
    subgoals: np.ndarray | None = None  # [G] proposals made (None: not recorded)
    reached: np.ndarray | None = None  # [G] of them reached
    identity: tuple = ()  # [G] {field: value} of GAME_IDENTITY

    def figure(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        """Per game (numerator, denominator) of a success figure: `success` (the game
        solved, over 1) or `subgoal_success` (subgoals reached, over subgoals made)."""
        if name == "success":
            return self.success.astype(float), np.ones(self.success.shape)
        if name == "subgoal_success" and self.subgoals is not None:
            return self.reached.astype(float), self.subgoals.astype(float)
        return None


def games_file(folder: str, set_name: str) -> str:
    return os.path.join(folder, "evaluation", f"{set_name}_games.jsonl")


def read_games(folder: str, set_name: str) -> Games | None:
    """A pipeline run's per-game outcomes on a set (`evaluation/<set>_games.jsonl`), or None
    when the run has no such file."""
    path = games_file(folder, set_name)
    if not os.path.exists(path):
        return None
    with open(path) as fp:
        rows = [json.loads(line) for line in fp if line.strip()]
    counts = all("subgoals" in r and "subgoals_reached" in r for r in rows)
    return Games(
        source=path,
        success=np.array([bool(r["success"]) for r in rows], bool),
        subgoals=np.array([r["subgoals"] for r in rows]) if counts else None,
        reached=np.array([r["subgoals_reached"] for r in rows]) if counts else None,
        identity=tuple({k: r[k] for k in GAME_IDENTITY if k in r} for r in rows),
    )  # fmt: skip


def solved_games(solved: str | None, source: str, identity: list | None = None) -> Games | None:
    """Per-game outcomes from a '0'/'1' string (`pipeline.starts.solved_string`). Each game
    is named by its index, and by the fields of `identity` ([G] {field: value}, e.g. the
    goal or file line `ppo_flat.py` records) when one is given for as many games."""
    if not isinstance(solved, str) or set(solved) - {"0", "1"}:
        return None
    named = identity if identity is not None and len(identity) == len(solved) else None
    return Games(source=source, success=np.array([c == "1" for c in solved], bool),
                 identity=tuple({"game": g} | (dict(named[g]) if named else {})
                                for g in range(len(solved))))  # fmt: skip


def check_same_games(a: Games, b: Games) -> None:
    """A `RefusedError` unless `a` and `b` are outcomes on the same games in the same order:
    as many, and every identity field that both rows of a game have equal."""
    if a.success.shape != b.success.shape:
        raise RefusedError(f"not the same games: {a.source} has {a.success.size} games, "
                           f"{b.source} has {b.success.size}")  # fmt: skip
    for g, (x, y) in enumerate(zip(a.identity, b.identity, strict=False)):
        differing = sorted(k for k in set(x) & set(y) if x[k] != y[k])
        if differing:
            here, there = ({k: row[k] for k in differing} for row in (x, y))
            raise RefusedError(
                f"not the same games: game {g} is {here} in {a.source} but {there} in {b.source}"
            )


BOOTSTRAP = {"test": "paired bootstrap over games", "resamples": 10_000, "seed": 0,
             "alpha": 0.05}  # fmt: skip
_CHUNK = 1000  # resamples drawn at a time (memory: _CHUNK x games indices)


def bootstrap_description(difference: str = "in mean success, higher row minus lower row"
                          ) -> str:  # fmt: skip
    """The test as the tables state it (`difference`: what is compared)."""
    b = BOOTSTRAP
    return (f"Test: {b['test']}: within each seed the game indices are resampled with "
            "replacement, the same indices for both rows, and the seeds are pooled; "
            f"{b['resamples']:,} resamples, numpy seed {b['seed']}; the difference "
            f"{difference}, its 95% percentile interval, and the "
            "one-sided p = the share of resamples with difference <= 0.  A claim is "
            f"*supported* when p < {b['alpha']}, *contradicted* when the interval lies below "
            "0, *not resolved* otherwise.")  # fmt: skip


def paired_bootstrap(pairs: list[tuple[Games, Games]], figure: str = "success",
                     resamples: int = BOOTSTRAP["resamples"],
                     seed: int = BOOTSTRAP["seed"]) -> dict | None:  # fmt: skip
    """The paired bootstrap of `BOOTSTRAP` for "row a's `figure` exceeds row b's", on one
    (a, b) pair of `Games` per seed (checked to be the same games); None when a pair lacks
    the figure's per-game counts.  The figure is pooled over all games of all seeds (the
    mean success over games; for subgoal success, reached over made)."""
    parts = []
    for a, b in pairs:
        check_same_games(a, b)
        fa, fb = a.figure(figure), b.figure(figure)
        if fa is None or fb is None:
            return None
        parts.append(np.stack([*fa, *fb]))  # [4, G]: a's num, den, b's num, den

    def difference(sums):  # sums [..., 4]
        a = sums[..., 0] / np.maximum(sums[..., 1], 1e-12)
        return a - sums[..., 2] / np.maximum(sums[..., 3], 1e-12)

    rng = np.random.default_rng(seed)
    sums = np.zeros((resamples, 4))
    for part in parts:  # seeds in the given order, then chunks: deterministic
        n = part.shape[1]
        for lo in range(0, resamples, _CHUNK):
            index = rng.integers(0, n, size=(min(_CHUNK, resamples - lo), n))
            sums[lo : lo + len(index)] += part[:, index].sum(-1).T
    observed = float(difference(np.sum([p.sum(1) for p in parts], 0)))
    diffs = difference(sums)
    low, high = (float(x) for x in np.percentile(diffs, [2.5, 97.5]))
    p = float(np.mean(diffs <= 0))
    verdict = ("supported" if p < BOOTSTRAP["alpha"] else
               "contradicted" if high < 0 else "not resolved")  # fmt: skip
    return {**BOOTSTRAP, "resamples": resamples, "seed": seed, "figure": figure,
            "games": int(sum(p.shape[1] for p in parts)), "difference": observed,
            "interval_95": [low, high], "p_one_sided": p, "verdict": verdict}  # fmt: skip


def claim_text(result: dict | None, missing: str = "no per-game outcomes: not tested") -> str:
    """'+0.041, 95% interval [+0.010, +0.072], p = 0.0040: supported' (or `missing`)."""
    if result is None:
        return missing
    low, high = result["interval_95"]
    p = result["p_one_sided"]
    p = f"p < {1 / result['resamples']:g}" if p == 0 else f"p = {p:.4f}"
    return (f"{result['difference']:+.3f}, 95% interval [{low:+.3f}, {high:+.3f}], {p}: "
            f"{result['verdict']}")  # fmt: skip


def play_sets(run, employees: dict, test_games: int, role: str = "employee") -> dict:
    """Each employee ({name: params}) under `run`'s manager, as the evaluation stage plays
    it (its key and acting options), on ADaPT's 200 games and, with `test_games` > 0, on
    the first `test_games` of the run's test games: {set: {name: figures}}, each with its
    success by planner-plan length. `role="manager"`: the params are managers, each over
    `run`'s employee."""
    if role not in ("employee", "manager"):
        raise ValueError(f"role must be 'employee' or 'manager', got {role!r}")
    import jax

    from scope_jax import keys
    from scope_jax.evaluation.games import adapt_path, evaluate_games, load_games
    from scope_jax.evaluation.hierarchical import solved_string
    from scope_jax.evaluation.reports import plan_lengths, success_by_plan_length
    from scope_jax.pipeline.budget import acting
    from scope_jax.pipeline.evaluation import test_games as run_test_games
    from scope_jax.pipeline.setup import rollout_models, rollout_width
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_book, default_world

    budget = run.budget
    tokenizer, world, book = default_tokenizer(), default_world(), default_book()
    sets = {}
    path = adapt_path("default")
    if path is not None:
        sets["adapt"] = load_games(path, book, world)[0]
    if test_games > 0:
        sets["test"] = run_test_games(run.dataset, world, run.identity["seed"],
                                      budget.evaluation.test_games)  # fmt: skip
        sets["test"] = jax.tree.map(lambda x: x[:test_games], sets["test"])
    models = rollout_models(
        run.config, rollout_width(run.config, *(t.commands for t in sets.values()))
    )
    key = keys.key_for(run.identity["seed"], "evaluation", keys.MEASURE)
    out = {}
    for set_name, task in sets.items():
        lengths = plan_lengths(world, task)
        out[set_name] = {}
        for name, params in employees.items():
            summary, trace = evaluate_games(
                models, run.agent.replace(**{role: params}), world, tokenizer.tables, task,
                key, budget.subgoal_budget, budget.rollout_steps, single_games=0,
                decomposition=budget.decomposition, **acting(budget),
            )  # fmt: skip
            success = np.asarray(trace.success)
            out[set_name][name] = {
                "games": int(success.size),
                "success": summary["success"],
                "subgoal_success": summary["subgoal_success"],
                "invalid_action_rate": summary["invalid_action_rate"],
                "solved": solved_string(success),
                "success_by_plan_length": success_by_plan_length(success, lengths),
            }
    return out
