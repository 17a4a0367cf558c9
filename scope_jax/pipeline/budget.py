"""How much each stage trains and evaluates: one budget class per stage, composed in `Budget`.

Presets (`scope_jax/presets.py`) scale these numbers, never the method.  A stage reads its
own part (`budget.ewm`, `budget.employee_cem`, ...) and the few figures several stages
share (the fields of `Budget` itself: which subgoals, how many held-out rows and starts,
the employee's step limit, the manager's subgoal budget).  What a finished stage's
identity covers is derived from this split and the stage graph (`graph.budget_identity`):
its own part, the shared fields it declares, and the same of every stage it needs.
"""

from __future__ import annotations

import dataclasses

from scope_jax.agents import cem

DECOMPOSITION = "llm"  # SCOPE's subgoals (f_dc)
HELDOUT = "valid"  # the split every held-out figure is measured on (test stays unseen)


@dataclasses.dataclass(frozen=True)
class AutoencoderBudget:
    epochs: int = 10
    batch_size: int | None = None  # None: the model config's


@dataclasses.dataclass(frozen=True)
class LatentsBudget:
    """The latent cache has no knobs of its own: it encodes every text of the dataset."""


@dataclasses.dataclass(frozen=True)
class EWMBudget:
    examples: int = 36_000  # subset of the train transitions
    epochs: int = 1
    # One extra env-labelled random action per recorded state (not in the paper, which
    # trains on the demonstrations' own transitions; about 45% of the mix is then invalid
    # where the demonstrations have 8%).
    random_actions: bool = True
    # An invalid example's weight in the loss: a number, or "balanced" (the train set's
    # n_valid / n_invalid).
    invalid_weight: float | str = 1.0
    # The acceptance threshold: 0.0 (probability 1/2), or calibrated on held-out recorded
    # transitions, the most accurate one that rejects at most `max_false_reject` of the
    # valid actions.  The CEM stages' world models use it.
    calibrate: bool = False
    max_false_reject: float = 0.02

    def __post_init__(self):
        if not (
            self.invalid_weight == "balanced"
            or (isinstance(self.invalid_weight, int | float) and self.invalid_weight > 0)
        ):
            raise ValueError(
                f"ewm.invalid_weight must be a positive number or 'balanced', "
                f"got {self.invalid_weight!r}"
            )


@dataclasses.dataclass(frozen=True)
class EmployeeBudget:
    examples: int = 40_000  # subset of train Φ
    epochs: int = 1
    rollout_modes: tuple[str, ...] = ("greedy", "sampled")  # decodings of the milestones


@dataclasses.dataclass(frozen=True)
class EmployeeCEMBudget:
    cem: cem.CEMConfig = cem.employee_cem()
    iterations: int = 100
    starts: int = 8192  # train Φ0 starts the rollouts sample from
    # Not the paper's (it draws every start from Φ0), an option to measure: the share of
    # the rollouts' starts drawn from the imitation employee's own missed subgoals on
    # `recovery_games` train games, the demonstration-subgoal oracle guiding it in the EWM
    # (`pipeline.starts.recovery_starts`): the off-demonstration states where the agent
    # stalls. 0: Φ0 only. 1,024 quick-preset train games gave 4,909 misses of 6,822
    # proposals in 14 min of one core; 256 give about a quarter of that in a quarter.
    recovery_share: float = dataclasses.field(default=0.0, metadata={"added_later": True})
    recovery_games: int = dataclasses.field(default=256, metadata={"added_later": True})


@dataclasses.dataclass(frozen=True)
class ManagerBudget:
    examples: int = 40_000  # subset of the train split's subgoal proposals
    epochs: int = 1


MANAGER_STARTS = ("tasks", "phi0", "generated")


@dataclasses.dataclass(frozen=True)
class ManagerCEMBudget:
    cem: cem.CEMConfig = cem.manager_cem()
    iterations: int = 50
    tasks: int = 4096  # train starts the rollouts sample from
    eval_games: int = 256  # held-out games of the before / after figures
    # Where the manager's rollouts start: "tasks", train tasks from the empty inventory;
    # "phi0", the paper's (s, g~, g, I) of Φ0: each subtrajectory's start state s of a
    # train trajectory, with its task; "generated" (not the paper's): task instances drawn
    # afresh as the demonstrations' generator draws them, none a held-out or evaluation
    # game, from the empty inventory (`starts.generated_tasks`).
    starts: str = "tasks"

    def __post_init__(self):
        if self.starts not in MANAGER_STARTS:
            raise ValueError(
                f"manager_cem.starts must be one of {MANAGER_STARTS}, got {self.starts!r}"
            )


@dataclasses.dataclass(frozen=True)
class EvaluationBudget:
    test_games: int = 1000
    adapt_file: str | None = "default"  # "default": ADaPT's 200 beside the checkout


@dataclasses.dataclass(frozen=True)
class Budget:
    """Every stage's budget, and the figures several stages share."""

    decomposition: str = DECOMPOSITION  # the subgoals every stage trains on
    eval_examples: int = 2_000  # held-out Φ rows / transitions for the metrics
    eval_starts: int = 512  # held-out Φ0 starts for the employee's true-env rollouts
    rollout_steps: int = 8  # employee steps per subgoal (App. B)
    subgoal_budget: int = 10  # manager proposals per game
    # How the agent acts wherever it is measured in the true env (the CEM stages' world
    # models take the same from their `CEMConfig`): after a failed greedy action, retry
    # with a sampled one (App. B's one retry per failed step; otherwise a greedy agent's
    # retry repeats the same action, so it is skipped); redraw a manager proposal that is
    # unparseable or already held; redraw one that repeats the subgoal the last episode
    # failed on without changing the inventory (not the paper's: a measured option).
    sampled_retry: bool = False
    resample_proposals: bool = False
    resample_repeats: bool = False
    # How often resumable checkpoints are written: in no identity, since it does not
    # change what a stage computes.
    checkpoint_every: int = 200  # training steps
    cem_checkpoint_every: int = 10  # CEM iterations
    autoencoder: AutoencoderBudget = AutoencoderBudget()
    latents: LatentsBudget = LatentsBudget()
    ewm: EWMBudget = EWMBudget()
    employee: EmployeeBudget = EmployeeBudget()
    employee_cem: EmployeeCEMBudget = EmployeeCEMBudget()
    manager: ManagerBudget = ManagerBudget()
    manager_cem: ManagerCEMBudget = ManagerCEMBudget()
    evaluation: EvaluationBudget = EvaluationBudget()


STAGE_PARTS = tuple(
    f.name for f in dataclasses.fields(Budget) if dataclasses.is_dataclass(f.default)
)
SHARED_FIELDS = tuple(f.name for f in dataclasses.fields(Budget) if f.name not in STAGE_PARTS)
UNTRACKED_FIELDS = ("checkpoint_every", "cem_checkpoint_every")


def acting(budget: Budget) -> dict:
    """How the agent acts in the true env (`agent_evaluate`'s keyword arguments)."""
    return {"sampled_retry": budget.sampled_retry, "resample_proposals": budget.resample_proposals,
            "resample_repeats": budget.resample_repeats}  # fmt: skip


def jsonable(value, identity: bool = False):
    """A budget value as JSON (dataclasses as dicts, tuples as lists).

    `identity`: as a stage's identity reads it, less the fields marked
    `metadata={"added_later": True}` that hold their default. Such a field is an option
    added after runs were made; at its default it behaves as those runs did, so they
    still load."""
    if dataclasses.is_dataclass(value):
        return {
            f.name: jsonable(getattr(value, f.name), identity)
            for f in dataclasses.fields(value)
            if not (identity and f.metadata.get("added_later")
                    and getattr(value, f.name) == f.default)
        }  # fmt: skip
    if isinstance(value, tuple):
        return [jsonable(v, identity) for v in value]
    return value


def replace(budget: Budget, **parts) -> Budget:
    """`budget` with stage parts given as dicts of overrides (or whole values) and shared
    fields replaced: `replace(b, ewm={"examples": 128}, rollout_steps=3)`."""
    changes = {}
    for name, value in parts.items():
        if name in STAGE_PARTS and isinstance(value, dict):
            changes[name] = dataclasses.replace(getattr(budget, name), **value)
        else:
            changes[name] = value
    return dataclasses.replace(budget, **changes)
