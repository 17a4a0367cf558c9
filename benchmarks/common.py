"""What every benchmark records beside its figures: the machine, the load, the command."""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys


def machine_info() -> dict:
    import jax

    from scope_jax.provenance import cpu_model, usable_cores

    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable_cores(),  # a pinned benchmark runs on fewer
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "load_average": list(os.getloadavg()),
    }


def run_header(name: str) -> dict:
    """What every benchmark's JSON opens with: what ran, when, where, on which code."""
    from scope_jax.provenance import code_version

    return {
        "benchmark": name,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(["python", *sys.argv]),
        **code_version(),  # commit, dirty
        "machine": machine_info(),
    }


def write_json(path: str, result: dict) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as fp:
        json.dump(result, fp, indent=1)
    os.replace(tmp, path)


def finish(result: dict, began: float, path: str) -> dict:
    """Stamp the wall time, write the result file and say where it went."""
    import time

    result["wall_time_s"] = time.perf_counter() - began
    write_json(path, result)
    print(f"written: {path}")
    return result
