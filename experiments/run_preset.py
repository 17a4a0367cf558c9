"""One `scope-jax run`, its small result files copied into experiments/results/.

    python experiments/run_preset.py --preset cpu [--subgoals llm] [--seed 0]
                                     [--out runs/cpu-llm-seed0] [--resume]

Runs the whole pipeline (finished stages in --out are skipped), then writes
experiments/results/run_<preset>_<subgoals>_seed<seed>.{json,md}: results.json (every
stage's figures), timings.json (wall time per stage, load averages) and the results table,
with the exact command, the machine and the date.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=("smoke", "quick", "cpu", "paper"))
    parser.add_argument("--subgoals", default="llm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args(argv)
    from scope_jax.pipeline.run import run_pipeline

    out = args.out or f"runs/{args.preset}-{args.subgoals}-seed{args.seed}"
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    result = run_pipeline(args.preset, out, args.seed, args.subgoals, resume=args.resume)
    command = "python experiments/run_preset.py " + " ".join(map(shlex.quote, argv or sys.argv[1:]))
    stem = os.path.join(RESULTS, f"run_{args.preset}_{args.subgoals}_seed{args.seed}")
    os.makedirs(RESULTS, exist_ok=True)
    with open(stem + ".json", "w") as fp:
        json.dump({"command": command, "started": started, "out": out,
                   "results": result["results"], "timings": result["timings"]}, fp, indent=2,
                  sort_keys=True, default=float)  # fmt: skip
        fp.write("\n")
    with open(stem + ".md", "w") as fp:
        fp.write(f"Command: `{command}` (started {started}; run folder `{out}`)\n\n")
        fp.write(result["table"] + "\n")
    print(result["table"])
    print(f"\nwritten: {stem}.json, {stem}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
