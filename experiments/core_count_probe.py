"""Which of a training step's numbers depend on how many cores XLA may use, and whether an
XLA flag removes the dependence: the probe behind README's "Same key, same numbers".

    python experiments/core_count_probe.py               # needs a machine with >= 2 cores

Each configuration (usable cores x `XLA_FLAGS`) runs in a fresh process pinned with
`os.sched_setaffinity` (XLA sizes its thread pool when it starts), computes on fixed
inputs the quick preset's autoencoder forward pass (logits, loss), the gradient of each
parameter, and a plain column sum of a [1024, 256] array, and hashes each result's bytes.
A part is *core-independent* under a flag set when its hash is the same at every core
count. Output: experiments/results/core_count_probe.{json,md}.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

# The flag sets tried: none (the default), then each XLA CPU switch that routes a dot or
# a reduction to another (possibly single-threaded) kernel.
FLAG_SETS = (
    "",
    "--xla_cpu_multi_thread_eigen=false",
    "--xla_cpu_experimental_ynn_fusion_type=",
    "--xla_cpu_experimental_ynn_fusion_type= --xla_cpu_multi_thread_eigen=false",
    "--xla_cpu_use_xnnpack=false",
)


def measure() -> dict:
    """{part: hash} in this process (run pinned by `main`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.training.synthetic import benchmark_setup

    def digest(tree) -> str:
        leaves = jax.tree.leaves(tree)
        return hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in leaves)).hexdigest()[:12]

    setup = benchmark_setup("autoencoder", "quick", default_tokenizer().vocab_size)
    model, params = setup.training.model, setup.state.params
    tokens = jnp.asarray(setup.batch["tokens"])
    out = {
        "forward: logits": digest(jax.jit(model.logits)(params, tokens)),
        "forward: loss": digest(jax.jit(lambda p, t: model.loss(p, t)[0])(params, tokens)),
    }
    grads = jax.jit(jax.grad(lambda p, t: model.loss(p, t)[0]))(params, tokens)
    for path, leaf in jax.tree_util.tree_flatten_with_path(grads)[0]:
        out[f"gradient: {jax.tree_util.keystr(path)}"] = digest(leaf)
    x = jnp.asarray(np.random.default_rng(0).standard_normal((1024, 256), np.float32))
    out["column sum [1024, 256] -> [256]"] = digest(jax.jit(lambda a: a.sum(0))(x))
    out["matmul [1024, 256] @ [256, 1024]"] = digest(jax.jit(lambda a: a @ a.T)(x))
    return out


def run_pinned(cores: int, flags: str) -> dict:
    """`measure()` in a fresh process on the first `cores` usable cores under `flags`."""
    mine = sorted(os.sched_getaffinity(0))[:cores]
    code = (f"import os, json, sys; os.sched_setaffinity(0, {mine!r}); "
            f"sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); "
            "import core_count_probe as p; print(json.dumps(p.measure()))")  # fmt: skip
    env = dict(os.environ, XLA_FLAGS=flags)
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, check=True)  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def compare(by_cores: dict[int, dict]) -> dict:
    """{part: whether every core count gave the same hash}."""
    first, *rest = by_cores.values()
    return {part: all(r[part] == h for r in rest) for part, h in first.items()}


def markdown(data: dict, meta: dict) -> str:
    cores = data["cores"]
    lines = ["# Which numbers depend on the cores XLA may use", "",
             f"Core counts compared: {', '.join(map(str, cores))}. Each cell: the same bytes "
             "at every core count (`same`) or not (`differs`).", "",
             "| part | " + " | ".join(f"`{f or '(no flags)'}`" for f in data["flags"]) + " |",
             "|---|" + "---|" * len(data["flags"])]  # fmt: skip
    parts = list(next(iter(data["same"].values())))
    for part in parts:
        cells = ["same" if data["same"][f][part] else "differs" for f in data["flags"]]
        lines.append(f"| {part} | " + " | ".join(cells) + " |")
    lines += ["", "The quick preset's autoencoder at its initial parameters on one synthetic "
              "batch (`training.synthetic.benchmark_setup`); each configuration a fresh "
              "process pinned with `os.sched_setaffinity`.", "",
              common.provenance_line(meta)]  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default=common.RESULTS)
    args = parser.parse_args(argv)
    began, started = time.perf_counter(), common.now()
    from scope_jax.provenance import usable_cores

    usable = usable_cores()
    if usable < 2:
        print(f"core_count_probe: this process may use {usable} core; it needs two to "
              "compare", file=sys.stderr)  # fmt: skip
        return 2
    cores = [1, usable]
    hashes, same = {}, {}
    for flags in FLAG_SETS:
        by_cores = {n: run_pinned(n, flags) for n in cores}
        hashes[flags] = {str(n): h for n, h in by_cores.items()}
        same[flags] = compare(by_cores)
        print(f"{flags or '(no flags)'}: {sum(same[flags].values())} of {len(same[flags])} "
              "parts core-independent", file=sys.stderr)  # fmt: skip
    meta = common.provenance(argv, started, began)
    data = {"cores": cores, "flags": list(FLAG_SETS), "same": same, "hashes": hashes, **meta}
    common.write_results("core_count_probe", data, markdown(data, meta), args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
