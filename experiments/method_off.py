"""A preset with every method option of the manager-RL work off (the method of commit
58a82ef) on today's code: what the named keys alone change, beside the preset as it is.

    python experiments/method_off.py --preset quick --out runs/quick-method-off

Writes `experiments/results/method_off_<preset>_seed<k>.{json,md}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def method_off(preset):
    """`preset` with the retry, EWM, CEM and manager-start options at their old defaults."""
    from scope_jax.agents import cem
    from scope_jax.pipeline import budget as B

    b = preset.budget

    def sizes(config: cem.CEMConfig, **base) -> cem.CEMConfig:
        keep = ("n_rollouts", "batch_size", "updates_per_rollout", "buffer_size", "replay_after")
        return cem.CEMConfig(**base, **{k: getattr(config, k) for k in keep})

    return dataclasses.replace(preset, budget=dataclasses.replace(
        b, sampled_retry=False, resample_proposals=False,
        ewm=B.EWMBudget(examples=b.ewm.examples, epochs=b.ewm.epochs),
        employee_cem=dataclasses.replace(b.employee_cem, cem=sizes(b.employee_cem.cem)),
        manager_cem=B.ManagerCEMBudget(
            cem=sizes(b.manager_cem.cem), iterations={"quick": 5}.get(preset.name,
                                                                       b.manager_cem.iterations),
            tasks=b.manager_cem.tasks, eval_games=b.manager_cem.eval_games,
        ),
    ))  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    from scope_jax import presets
    from scope_jax.pipeline.run import run_pipeline

    presets.PRESETS[args.preset] = method_off(presets.get_preset(args.preset))
    result = run_pipeline(args.preset, args.out, args.seed, progress=False)
    stem = os.path.join(HERE, "results", f"method_off_{args.preset}_seed{args.seed}")
    command = "python experiments/method_off.py " + " ".join(argv or sys.argv[1:])
    with open(stem + ".json", "w") as fp:
        json.dump({"command": command, **result}, fp, indent=2, sort_keys=True, default=float)
    with open(stem + ".md", "w") as fp:
        fp.write(f"Command: `{command}`\n\n{result['table']}\n")
    print(result["table"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
