"""Every preset of the project in one table: how much data, which model widths, what budget.

A preset is one value, `Preset(data=..., models=..., budget=...)`, and every command reads
it from here (`scope-jax run --preset X`, `scope-jax data --preset X`, the experiments and
the benchmarks): `smoke` for the test suite, `quick` for the README's first command,
`cpu` for the CPU reproduction, `paper` for Appendix B at full scale.  Presets scale
sizes, widths and iterations; the method is the same in all of them.

`scope-jax presets [NAME]` prints them in full.  To add one, add an entry to `PRESETS`
(and, for new model widths, one to `models.config`'s width table under the same name).
"""

from __future__ import annotations

import dataclasses
import json

from scope_jax.agents import cem
from scope_jax.data.demos import DemoConfig
from scope_jax.errors import ConfigError
from scope_jax.pipeline.budget import (
    AutoencoderBudget,
    Budget,
    EmployeeBudget,
    EmployeeCEMBudget,
    EvaluationBudget,
    EWMBudget,
    ManagerBudget,
    ManagerCEMBudget,
    jsonable,
)
from scope_jax.planning.planner import PLAN_NODES


@dataclasses.dataclass(frozen=True)
class DataSizes:
    """How large each split is, and how the demonstrations are generated: `n_valid` and
    `n_test` distinct task instances (one trajectory each); `n_train + n_valid + n_test`
    trajectories are generated, and train keeps those of the other instances."""

    n_train: int
    n_valid: int
    n_test: int
    demos: DemoConfig


# The method as the paper describes it, the same in every preset (each is an option whose
# default is the project's earlier reading; `docs/ARCHITECTURE.md` and the option's
# docstring say what it does):
#   * App. B's one retry per failed step, for a greedy agent too: the retry is sampled;
#     the manager redraws a proposal that does not parse or is already held;
#   * the MWM returns the start state when a subgoal is not reached;
#   * the manager's CEM starts from Φ0 states, as the paper samples (s, g~, g, I) ∈ Φ0;
#   * CEM's step is the paper's weighted NLL alone (`imitation_loss` off). The imitation
#     objective's latent-match term, applied to the policy's own sampled texts, turned the
#     employee's CEM harmful on cpu seed 0: held-out Φ0 subgoal success 0.852 -> 0.818 and
#     the agent on ADaPT 0.545 -> 0.435, where the NLL alone gave 0.885 and 0.515 (26 / 10
#     games against the former, p 0.011; experiments/results/employee_rl_cpu_seed0_e.md).
#     The manager's CEM likewise: the paper's equation for both roles;
#   * the EWM trains on the demonstrations' own transitions, its classes weighed to
#     balance, its threshold calibrated on held-out ones (<= 2% valid actions rejected),
#     and an accepted action the rules cannot apply counts as invalid (so it is retried).
#   * the manager's CEM at Appendix B's rate, 1e-4: at 1e-3 (the quick and cpu presets'
#     rate until 2026-12-17) cpu seed 0's held-out success fell 0.379 -> 0.219, at 1e-4
#     it went 0.379 -> 0.391 (experiments/results/manager_rl_cpu_seed0.md).
ACTING = {"sampled_retry": True, "resample_proposals": True}
EWM_METHOD = {"random_actions": False, "invalid_weight": "balanced", "calibrate": True}
EMPLOYEE_CEM_METHOD = {"sampled_retry": True, "imitation_loss": False, "ewm_valid_if_applied": True}
MANAGER_CEM_METHOD = {**EMPLOYEE_CEM_METHOD, "resample_proposals": True, "revert_unreached": True}


def employee_cem(**sizes) -> cem.CEMConfig:
    return cem.employee_cem(**EMPLOYEE_CEM_METHOD, **sizes)


def manager_cem(**sizes) -> cem.CEMConfig:
    return cem.manager_cem(**MANAGER_CEM_METHOD, **sizes)


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    about: str
    data: DataSizes
    models: str  # the width table's entry in `scope_jax.models.config`
    budget: Budget


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "smoke",
            "every stage at toy sizes, in minutes on a CPU (the test suite's end-to-end run)",
            # One planner capacity group compiles in a third of the time.
            DataSizes(
                64, 16, 16, DemoConfig(n_trajectories=256, lanes=64, capacities=(PLAN_NODES,))
            ),
            "smoke",
            Budget(
                **ACTING,
                eval_examples=32,
                eval_starts=8,
                rollout_steps=3,
                subgoal_budget=3,
                checkpoint_every=4,
                cem_checkpoint_every=1,
                autoencoder=AutoencoderBudget(epochs=1),
                ewm=EWMBudget(examples=128, **EWM_METHOD),
                employee=EmployeeBudget(examples=128),
                employee_cem=EmployeeCEMBudget(
                    cem=employee_cem(
                        n_rollouts=8,
                        batch_size=16,
                        updates_per_rollout=2,
                        buffer_size=256,
                        replay_after=64,
                    ),
                    iterations=2,
                    starts=64,
                ),
                manager=ManagerBudget(examples=64),
                manager_cem=ManagerCEMBudget(
                    cem=manager_cem(
                        n_rollouts=2,
                        batch_size=8,
                        updates_per_rollout=1,
                        buffer_size=128,
                        replay_after=32,
                    ),
                    iterations=2,
                    tasks=16,
                    eval_games=4,
                ),
                evaluation=EvaluationBudget(test_games=8, adapt_file=None),
            ),
        ),
        Preset(
            "quick",
            "the README's first command: the whole pipeline, 9-11 min on 2 CPU cores",
            DataSizes(8_000, 1_000, 1_000, DemoConfig(n_trajectories=8192)),
            # The cpu preset's widths, fewer examples and iterations. Seed 0, ADaPT / test
            # split (experiments/results/): at the quick widths (half of these) the agent
            # was below the random one, 0.195 / 0.148 in 25.2 min on shared cores
            # (run_quick_llm_seed0_ca4f5b3.md); these sizes give 0.305 / 0.330 in 13.6 min
            # on one machine (run_quick_llm_seed0_3474c6e.md) and 0.335 / 0.310 in 7.9 min
            # on a faster one (run_quick_llm_seed0_421978b.md: another CPU rounds
            # differently, so the trained numbers differ too), 0.285 / 0.290 in 6.2 min
            # since the held-out splits hold distinct instances (run_quick_llm_seed0_
            # bccabd6.md; seeds 0-2 on ADaPT 0.303 +- 0.024, seeds_quick_llm_bccabd6.md).
            # With every train Φ row for the employee (below) seeds 0-2 reach 0.365 on
            # ADaPT, +0.062 paired over their 600 games (p 0.0002;
            # compare_quick_employee_all_rows_adapt.md; seeds_quick_llm_18a101d.md). Every train Φ
            # row, 2x the EWM's examples, 5 CEM iterations each and 200 test games gave
            # 0.420 / 0.305 in 16.5 min before the split change (quick_tuning_seed0.md,
            # candidate A). Most of the two CEM
            # stages' time is compiling and measuring, not iterating.
            "cpu",
            Budget(
                **ACTING,
                eval_examples=1_000,
                eval_starts=256,
                autoencoder=AutoencoderBudget(epochs=4),
                ewm=EWMBudget(examples=4_000, **EWM_METHOD),
                # Every train Φ row (~61.5K at these data sizes), as the cpu preset: there
                # 60K rows against all of them moved ADaPT 0.545 -> 0.670 (cpu seed 0).
                employee=EmployeeBudget(examples=10**9, rollout_modes=()),
                employee_cem=EmployeeCEMBudget(
                    cem=employee_cem(n_rollouts=64, batch_size=32),
                    iterations=3,
                    starts=4096,
                ),
                # Every train row for the manager too (~20.7K llm, ~35K hand at these data
                # sizes). At 8,000 the imitation manager was under-trained: held-out
                # proposal exact match 0.76 (llm) and 0.44 (hand, whole inventories),
                # and the same runs' managers retrained on every row lift seed 0 on
                # ADaPT from 0.360 to 0.450 (llm) and 0.190 to 0.425 (hand), paired sign
                # tests p 1e-4 and 2e-13 (experiments/results/manager_budget_quick_*.md).
                manager=ManagerBudget(examples=10**9),
                manager_cem=ManagerCEMBudget(
                    cem=manager_cem(),
                    iterations=3,
                    tasks=2048,
                    eval_games=32,
                    starts="phi0",
                ),
                evaluation=EvaluationBudget(test_games=100),
            ),
        ),
        Preset(
            "cpu",
            "the CPU reproduction (<= 90 min on 2 cores)",
            DataSizes(20_000, 1_000, 1_000, DemoConfig(n_trajectories=8192)),
            "cpu",
            Budget(
                **ACTING,
                # 6 epochs: seed 0's held-out exact match was 0.852 after epoch 6 and
                # 0.848 after epoch 10 of the 10-epoch run; the 4 saved epochs (~10 min)
                # pay for the employee's larger set.
                autoencoder=AutoencoderBudget(epochs=6),
                ewm=EWMBudget(examples=36_000, **EWM_METHOD),
                # Every train Φ row (~152K): with 60K the cpu seed-0 agent scored 0.545
                # on ADaPT, with all of them 0.670 under the same manager (37 / 12
                # games, p 0.0005; experiments/results/employee_budget_cpu_seed0.md).
                employee=EmployeeBudget(examples=10**9),
                employee_cem=EmployeeCEMBudget(
                    cem=employee_cem(n_rollouts=64, batch_size=64),
                    iterations=40,
                ),
                manager=ManagerBudget(examples=24_000),
                manager_cem=ManagerCEMBudget(cem=manager_cem(), iterations=20, starts="phi0"),
            ),
        ),
        Preset(
            "paper",
            "Appendix B at full scale (the paper's 500K + 1K + 1K), for an accelerator",
            DataSizes(500_000, 1_000, 1_000, DemoConfig()),
            "paper",
            Budget(
                **ACTING,
                autoencoder=AutoencoderBudget(epochs=2000),
                ewm=EWMBudget(examples=10**9, epochs=200, **EWM_METHOD),
                employee=EmployeeBudget(examples=10**9, epochs=20),
                employee_cem=EmployeeCEMBudget(cem=employee_cem(), iterations=2000),
                manager=ManagerBudget(examples=10**9, epochs=20),
                manager_cem=ManagerCEMBudget(cem=manager_cem(), iterations=2000, starts="phi0"),
            ),
        ),
    )
}


def get_preset(name: str) -> Preset:
    """The preset called `name`; a `ConfigError` naming the choices otherwise."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def preset_dict(preset: Preset) -> dict:
    """The preset in full, as JSON (what results files record)."""
    return jsonable(preset)


def describe(preset: Preset) -> str:
    """The preset in full, readable: `scope-jax presets NAME`."""
    return f"# {preset.name}: {preset.about}\n" + json.dumps(preset_dict(preset), indent=2)
