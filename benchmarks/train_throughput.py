"""Examples per second of each model's jitted train step, per preset, on this machine.

Each model's `train_step` (one optax update: forward, backward, optimizer) is compiled
once and timed on a fixed synthetic batch of the preset's batch size
(`scope_jax.training.synthetic.benchmark_setup`); examples/s = batch / seconds per step
(best of the repeats; the median is kept too). The vocabulary is the world's tokenizer.

    python benchmarks/train_throughput.py                 # cpu and paper presets
    python benchmarks/train_throughput.py --presets quick --steps 2 --output /tmp/t.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import run_header, write_json  # noqa: E402
from scope_jax.text.tokenizer import default_tokenizer  # noqa: E402
from scope_jax.training.synthetic import MODELS, benchmark_setup  # noqa: E402

DEFAULT_OUTPUT = os.path.join(os.path.dirname(__file__), "results", "train_throughput.json")


def time_model(model: str, preset: str, vocab_size: int, steps: int) -> dict:
    setup = benchmark_setup(model, preset, vocab_size)
    step = setup.training.train_step
    start = time.perf_counter()
    state, _ = jax.block_until_ready(step(setup.state, setup.batch, setup.key))
    compile_s = time.perf_counter() - start
    times = []
    for k in range(steps):
        start = time.perf_counter()
        state, _ = jax.block_until_ready(step(state, setup.batch, jax.random.fold_in(setup.key, k)))
        times.append(time.perf_counter() - start)
    best = min(times)
    return {
        "batch_size": setup.batch_size,
        "compile_s": compile_s,
        "seconds_per_step_best": best,
        "seconds_per_step_median": statistics.median(times),
        "examples_per_s": setup.batch_size / best,
        "examples_per_s_median": setup.batch_size / statistics.median(times),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", default="cpu,paper", help="comma-separated presets")
    parser.add_argument("--models", default=",".join(MODELS), help="comma-separated models")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per model (>= 1)")
    parser.add_argument("--output", default=DEFAULT_OUTPUT)
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    models = args.models.split(",")
    unknown = sorted(set(models) - set(MODELS))
    if unknown:
        parser.error(f"unknown model(s) {', '.join(unknown)}; choose from {', '.join(MODELS)}")
    vocab_size = default_tokenizer().vocab_size
    started = time.perf_counter()
    result = run_header("train_throughput")
    result["vocab_size"] = vocab_size
    result["examples_per_s"] = {}
    for preset in args.presets.split(","):
        for model in models:
            figures = time_model(model, preset, vocab_size, args.steps)
            result["examples_per_s"].setdefault(preset, {})[model] = figures
            print(
                f"{preset:<6} {model:<12} batch {figures['batch_size']:>4}  "
                f"{figures['examples_per_s']:>10.1f} examples/s  "
                f"(compile {figures['compile_s']:.1f} s)",
                flush=True,
            )
    result["wall_time_s"] = time.perf_counter() - started
    write_json(args.output, result)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
