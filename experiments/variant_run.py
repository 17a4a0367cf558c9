"""One variant's pipeline run in an experiment root, as `table1.py` and `subgoal_quality.py`
make it (`common.variant_run`), but side by side with the others: a variant other than
`llm` waits for the `llm` run's shared stages (its dataset, autoencoder and EWM) instead of
finishing the whole `llm` run first, so that two cores run two variants at once.

    taskset -c 0 python experiments/variant_run.py --root runs/experiments --seed 2 --variant llm &
    taskset -c 1 python experiments/variant_run.py --root runs/experiments --seed 2 --variant hand

The `llm` run makes the shared stages first (about 20 min of one core at the cpu preset);
the waiting variant then links them (`run.link_shared`) and trains the rest.  The run is
the same pipeline call as `common.variant_run`'s (`common.variant_pipeline`), so its files
are the same as the sequential scripts'; `table1.py --no-train` then tabulates them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

SHARED_DONE = os.path.join("ewm", "result.json")  # the last shared stage to finish


def wait_for_shared(base: str, poll_s: float = 30.0, timeout_s: float | None = None) -> None:
    """Return once the llm run in `base` has finished its shared stages (raise on timeout)."""
    began = time.monotonic()
    while not os.path.exists(os.path.join(base, SHARED_DONE)):
        if timeout_s is not None and time.monotonic() - began > timeout_s:
            raise TimeoutError(f"{base} has not finished its shared stages (no {SHARED_DONE}) "
                               f"after {timeout_s:.0f} s; is its llm run going?")  # fmt: skip
        time.sleep(poll_s)


def run_variant(root: str, preset: str, seed: int, variant: str, progress: bool = True,
                poll_s: float = 30.0, timeout_s: float | None = None) -> dict:  # fmt: skip
    if variant != common.BASE_VARIANT:
        wait_for_shared(common.run_folder(root, preset, seed, common.BASE_VARIANT), poll_s,
                        timeout_s)  # fmt: skip
    return common.variant_pipeline(root, preset, seed, variant, progress)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", default=common.DEFAULT_ROOT)
    parser.add_argument("--preset", default="cpu", choices=("smoke", "quick", "cpu", "paper"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variant", default=common.BASE_VARIANT,
                        choices=common.DATASET_SUBGOALS)  # fmt: skip
    parser.add_argument(
        "--wait-hours",
        type=float,
        default=3.0,
        help="how long a variant waits for the llm run's shared stages",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    common.enable_compilation_cache(args.root)
    began = time.perf_counter()
    run_variant(args.root, args.preset, args.seed, args.variant, progress=not args.quiet,
                timeout_s=args.wait_hours * 3600)  # fmt: skip
    print(
        f"{args.variant} seed {args.seed}: finished in {(time.perf_counter() - began) / 60:.1f} "
        f"min ({common.run_folder(args.root, args.preset, args.seed, args.variant)})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
