"""Keep a root of finished experiment runs as the small files the tables and figures read,
so that a table over seeds trained in different sessions (or on different machines) can be
made from the repository alone.

    python experiments/archive_runs.py --root /work/runs/experiments-c3ecbdb --preset cpu \\
        --seeds 0 1 --to experiments/runs/cpu-c3ecbdb
    python experiments/table1.py --preset cpu --seeds 0 1 2 --no-train \\
        --root experiments/runs/cpu-c3ecbdb

A seed of the `cpu` preset takes about 1.5 h per core for Table 1 and 2 h for
`subgoal_quality.py` here, more than a working session leaves beside other work; the runs'
checkpoints and datasets (hundreds of MB) are not for a repository.  What `table1.py
--no-train`, `subgoal_quality.py --no-train` and `figures.py` read is: each run's
`results.json`, `run.json`, every stage's `result.json` and `metrics.jsonl`, the
evaluation's per-game outcomes (`evaluation/<set>_games.jsonl`), Figs. 4 and 5's cached
checkpoint points (`fig4_points.json`, `fig5_points.json`, written by `figures.py` while the
checkpoints exist) and each seed's `baseline_rows.json`.  Those are copied, with the layout
kept (`<to>/<preset>/seed<k>/<variant>/...`), so `<to>` serves as those scripts' `--root`.

Only finished runs (a `results.json`) are kept, and only what the run folder itself holds:
linked stages (a variant's shared dataset, autoencoder and EWM are links to the `llm` run's)
are kept once, where they are real, except where the run they link into is unfinished (an
`llm` run stopped once its shared stages were done): those are kept with the variant.
Datasets (`data/`), checkpoints and the latent cache are left out, as is any file over
`--max-mb`.  Archiving again adds what is new; a file
that would replace an archived one with other contents is refused (exit 2, naming it), so
an archive never mixes two runs of one seed and variant.  `<to>/archive.json` lists every
file with its SHA-256, the commit and tree state of each run, and where it was copied from.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402
import figures  # noqa: E402

KEPT_SUFFIXES = (".json", ".jsonl", ".md")
SKIPPED_DIRS = ("data", "checkpoints")  # datasets, orbax checkpoints (the latent cache is .npz)
MANIFEST = common.ARCHIVE_MANIFEST
# What figures.py computes from a run's checkpoints (Fig. 4's manager checkpoints, Fig. 5's
# employee checkpoints) and caches in the run folder, for the runs it draws.
POINTS_FILES = (figures.FIG4_FILE, figures.FIG5_FILE)
TABLE1_VARIANTS = ("llm", "hand", "flat")


class ArchiveError(Exception):
    """An archive refused: it would replace an archived file with other contents."""


def sha256(path: str) -> str:
    from scope_jax.data.storage import file_sha256

    return file_sha256(path)


def kept_files(folder: str, max_bytes: int) -> tuple[list[str], list[str]]:
    """(kept, left out) paths relative to `folder`: the small result files it really holds
    (links, datasets, checkpoints and the latent cache left out; files over `max_bytes`
    left out and named)."""
    kept, left = [], []
    for here, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if d not in SKIPPED_DIRS
                         and not os.path.islink(os.path.join(here, d)))  # fmt: skip
        for name in sorted(files):
            path = os.path.join(here, name)
            relative = os.path.relpath(path, folder)
            if os.path.islink(path) or not name.endswith(KEPT_SUFFIXES):
                continue
            (kept if os.path.getsize(path) <= max_bytes else left).append(relative)
    return kept, left


def links_to_unfinished_runs(folder: str) -> list[str]:
    """The linked stages of a run folder (a variant's shared autoencoder, EWM, ...) whose
    link points into a run that has no `results.json`: an `llm` run stopped once its shared
    stages were done. Those stages are archived with the variant that used them, since no
    finished run will archive them where they are real (datasets are still left out)."""
    from scope_jax.pipeline.run import RESULTS_FILE

    out = []
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        if name in SKIPPED_DIRS or not (os.path.islink(path) and os.path.isdir(path)):
            continue
        owner = os.path.dirname(os.path.realpath(path))
        if not os.path.isfile(os.path.join(owner, RESULTS_FILE)):
            out.append(name)
    return out


def finished_runs(root: str, preset: str, seed: int) -> list[str]:
    """The variant folders of one seed that hold a finished run (`results.json`)."""
    from scope_jax.pipeline.run import RESULTS_FILE

    folder = os.path.dirname(common.run_folder(root, preset, seed, "llm"))
    if not os.path.isdir(folder):
        return []
    return sorted(v for v in os.listdir(folder)
                  if os.path.isfile(os.path.join(folder, v, RESULTS_FILE)))  # fmt: skip


BASELINE_FILE = "baseline_rows.json"  # table1.py's per-seed rows (written after its runs)


def planned_copies(root: str, preset: str, seeds, to: str, max_bytes: int) -> dict:
    """What archiving would do, nothing written: {pairs: [(source, target)], left_out,
    unfinished, runs: {archive key: made_by | from}, missing: [(where, file)]} (`missing`:
    what figures.py and table1.py compute from checkpoints and would lack in the archive)."""
    from scope_jax.pipeline.run import RESULTS_FILE

    plan = {"pairs": [], "left_out": [], "unfinished": [], "runs": {}, "missing": []}
    for seed in seeds:
        variants = finished_runs(root, preset, seed)
        if not variants:
            plan["unfinished"].append(f"seed {seed}: no finished run")
            continue
        seed_dir = os.path.dirname(common.run_folder(root, preset, seed, "llm"))
        seed_to = os.path.dirname(common.run_folder(to, preset, seed, "llm"))
        for name in sorted(os.listdir(seed_dir)):  # the seed's own files (baseline rows)
            path = os.path.join(seed_dir, name)
            if os.path.isfile(path) and not os.path.islink(path) and name.endswith(KEPT_SUFFIXES):
                big = os.path.getsize(path) > max_bytes
                (plan["left_out"].append(path) if big
                 else plan["pairs"].append((path, os.path.join(seed_to, name))))  # fmt: skip
            elif os.path.isdir(path) and name not in variants:
                plan["unfinished"].append(f"seed {seed}: {name} (no {RESULTS_FILE})")
        if set(TABLE1_VARIANTS) <= set(variants) and BASELINE_FILE not in os.listdir(seed_dir):
            plan["missing"].append((os.path.relpath(seed_to, to), BASELINE_FILE))
        for variant in variants:
            folder = common.run_folder(root, preset, seed, variant)
            target = common.run_folder(to, preset, seed, variant)
            kept, left = kept_files(folder, max_bytes)
            for stage in links_to_unfinished_runs(folder):
                linked, big = kept_files(os.path.join(folder, stage), max_bytes)
                kept += [os.path.join(stage, r) for r in linked]
                left += [os.path.join(stage, r) for r in big]
            plan["pairs"] += [(os.path.join(folder, r), os.path.join(target, r)) for r in kept]
            plan["left_out"] += [os.path.join(folder, r) for r in left]
            made = common.run_made_by(folder)
            key = os.path.relpath(target, to)
            plan["runs"][key] = made | {"from": os.path.abspath(folder)}
            if variant in TABLE1_VARIANTS:
                missing = [n for n in POINTS_FILES if not os.path.exists(os.path.join(folder, n))]
                plan["missing"] += [(key, name) for name in missing]
    return plan


def _read_manifest(to: str) -> dict:
    path = os.path.join(to, MANIFEST)
    if not os.path.exists(path):
        return {"files": {}, "runs": {}}
    with open(path) as fp:
        return json.load(fp)


def _clashes(plan: dict, digests: dict, manifest: dict, to: str) -> list[str]:
    """Every archived file or run the plan would replace with another: a file on disk or in
    the manifest with other contents, a run recorded as made by another commit or tree."""
    out = []
    for source, target in plan["pairs"]:
        recorded = manifest["files"].get(os.path.relpath(target, to))
        on_disk = sha256(target) if os.path.exists(target) else None
        if any(d is not None and d != digests[target] for d in (recorded, on_disk)):
            out.append(f"{target} (from {source})")
    for key, made in plan["runs"].items():
        before = manifest["runs"].get(key)
        if before and {k: before.get(k) for k in ("commit", "dirty")} != common.made_by(made):
            out.append(f"{key}: archived from {common.commit_label(before)}, now "
                       f"{common.commit_label(made)}")  # fmt: skip
    return out


def archive(root: str, preset: str, seeds, to: str, max_bytes: int) -> dict:
    """Copy the finished runs of `seeds` under `root` into `to` and update its manifest;
    returns the plan (`planned_copies`) with how many files were `copied` and `unchanged`.
    Refuses (ArchiveError, before copying anything) a file that would replace an archived
    one with other contents (on disk, or recorded in the manifest though deleted since) and
    a run archived before from another commit; a file that changes while it is copied is
    refused too, and nothing of it is left in the archive."""
    plan = planned_copies(root, preset, seeds, to, max_bytes)
    manifest = _read_manifest(to)
    digests = {target: sha256(source) for source, target in plan["pairs"]}
    clashes = _clashes(plan, digests, manifest, to)
    if clashes:
        raise ArchiveError("refusing to replace archived files or runs with others (an "
                           "archive holds one run per seed and variant: archive these to "
                           "another --to):\n  " + "\n  ".join(clashes))  # fmt: skip
    copied = 0
    for source, target in plan["pairs"]:
        if os.path.exists(target):
            continue
        os.makedirs(os.path.dirname(target), exist_ok=True)
        partial = target + ".partial"
        shutil.copyfile(source, partial)
        if sha256(partial) != digests[target]:  # written to while we archive
            os.remove(partial)
            raise ArchiveError(f"{source} changed while it was archived (is a script still "
                               "writing it?); archive again when it is done")  # fmt: skip
        os.replace(partial, target)
        copied += 1
    manifest["files"] |= {os.path.relpath(t, to): d for t, d in digests.items()}
    for key, made in plan["runs"].items():  # a run keeps the folder it was first copied from
        manifest["runs"].setdefault(key, made)
    manifest["updated"] = common.now()
    os.makedirs(to, exist_ok=True)
    with open(os.path.join(to, MANIFEST), "w") as fp:
        json.dump(manifest, fp, indent=2, sort_keys=True)
        fp.write("\n")
    return plan | {"copied": copied, "unchanged": len(plan["pairs"]) - copied}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, help="the experiment runs' root")
    parser.add_argument("--preset", default="cpu", choices=("smoke", "quick", "cpu", "paper"))
    parser.add_argument("--seeds", type=int, nargs="+", required=True)
    parser.add_argument("--to", required=True, help="the archive (serves as --root afterwards)")
    parser.add_argument("--max-mb", type=float, default=4.0,
                        help="files larger than this are left out and named")  # fmt: skip
    args = parser.parse_args(argv)
    began = time.perf_counter()
    try:
        done = archive(args.root, args.preset, args.seeds, args.to, int(args.max_mb * 2**20))
    except ArchiveError as error:
        print(f"archive_runs: {error}", file=sys.stderr)
        return 2
    for key, made in done["runs"].items():
        print(f"archived: {key}: {common.commit_label(made)}")
    for line in done["unfinished"]:
        print(f"not archived (unfinished): {line}")
    for path in done["left_out"]:
        print(f"left out (over {args.max_mb} MB): {path}")
    for where, name in done["missing"]:
        script = "table1.py" if name == BASELINE_FILE else "figures.py"
        print(f"no {name} in {where}: run experiments/{script} on the runs before their "
              "checkpoints are gone, then archive again")  # fmt: skip
    print(
        f"{done['copied']} files copied, {done['unchanged']} already archived, "
        f"{time.perf_counter() - began:.1f} s"
    )
    return 0 if done["runs"] else 1


if __name__ == "__main__":
    sys.exit(main())
