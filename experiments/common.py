"""What the experiment scripts share: the run folders of the variants, one dataset,
autoencoder and EWM per (preset, seed) for all of them, and the result files.

    <root>/<preset>/seed<k>/llm/          the first variant run: builds the dataset with
                                          every decomposition of `DATASET_SUBGOALS` and
                                          trains the autoencoder and the EWM
    <root>/<preset>/seed<k>/<variant>/    every other variant: `data`, `autoencoder` and
                                          `ewm` are links to the llm run's (`run.link_shared`)

The decomposition is the only thing that differs between the variants' runs, so the table
costs one autoencoder and one EWM per seed, not one per row.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
DEFAULT_ROOT = "runs/experiments"
# Every decomposition an experiment trains on: one dataset holds them all.
DATASET_SUBGOALS = ("llm", "hand", "flat", "noqty", "remap-0.25", "remap-0.5", "remap-1.0")
BASE_VARIANT = "llm"


def enable_compilation_cache(root: str) -> None:
    """A persistent XLA cache under `root`: the variants compile the same programs, and a
    cached executable is the same program (results unchanged, compile time saved)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", os.path.abspath(os.path.join(root, "xla")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def run_folder(root: str, preset: str, seed: int, variant: str) -> str:
    return os.path.join(root, preset, f"seed{seed}", variant)


def variant_run(root: str, preset: str, seed: int, variant: str, progress: bool = True,
                resume: bool = True) -> dict:  # fmt: skip
    """The finished pipeline run of one decomposition (trained here unless already done)."""
    from scope_jax.pipeline.run import run_pipeline

    base = run_folder(root, preset, seed, BASE_VARIANT)
    if variant != BASE_VARIANT:
        variant_run(root, preset, seed, BASE_VARIANT, progress, resume)
    return run_pipeline(
        preset, run_folder(root, preset, seed, variant), seed, variant, resume=resume,
        progress=progress, dataset_subgoals=DATASET_SUBGOALS,
        share_from=None if variant == BASE_VARIANT else base,
    )  # fmt: skip


def provenance(argv, started: str, began: float) -> dict:
    import time

    import jax

    return {
        "command": "python " + " ".join(map(shlex.quote, [sys.argv[0], *(argv or sys.argv[1:])])),
        "started": started,
        "wall_s": time.perf_counter() - began,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} "
                   f"on {jax.default_backend()}",
    }  # fmt: skip


def provenance_line(meta: dict) -> str:
    """The closing line of every results table: the command, the machine, the wall time."""
    return (f"Command: `{meta['command']}`; {meta['machine']}; wall time of this call "
            f"{meta['wall_s'] / 60:.1f} min.")  # fmt: skip


def now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def write_results(stem: str, data: dict, table: str, results: str = RESULTS) -> None:
    """`<results>/<stem>.json` (the numbers) and `.md` (the table), and the table printed."""
    os.makedirs(results, exist_ok=True)
    path = os.path.join(results, stem)
    with open(path + ".json", "w") as fp:
        json.dump(data, fp, indent=2, sort_keys=True, default=float)
        fp.write("\n")
    with open(path + ".md", "w") as fp:
        fp.write(table + "\n")
    print(table)
    print(f"\nwritten: {path}.json, {path}.md")
