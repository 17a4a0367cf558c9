"""What went wrong in an evaluation: reports computed from a `rollout.ManagerTrace` alone.

Pure numpy functions of a batched trace (leading axis: games), so they apply to any
agent's evaluation (SCOPE, its ablations, the random agent) and to hand-made traces:

* `invalid_rates`: invalid actions per attempt (every attempt, retries included, as the
  env counts steps) and per decision (an executed step whose action, after its retry if
  any, was still invalid);
* `success_by_plan_length`: success per bucket of the expert planner's plan length
  (3-4, 5-8, 9-16, 17+ steps), the games' lengths from `plan_lengths`; shorter plans and
  games the planner does not solve are reported apart;
* `proposal_report`: the manager's proposals that were unparseable, already held when
  made, or repeated (the same text as an earlier parsed proposal of the same game);
* `goal_coverage`: success on games whose goal the training data has or lacks, and over
  distinct task instances (a split by task instance puts a goal with a single instance
  whole into one split, ~50 copies of one task).
"""

from __future__ import annotations

import jax
import numpy as np

from scope_jax.planning.planner import rollout_plan

# (low, high) plan lengths, high None: unbounded.
PLAN_BUCKETS: tuple[tuple[int, int | None], ...] = ((3, 4), (5, 8), (9, 16), (17, None))


def _rate(numerator, denominator) -> float | None:
    denominator = int(denominator)
    return float(numerator) / denominator if denominator else None


def invalid_rates(trace) -> dict:
    """Invalid actions per attempt and per decision, over all games of the trace."""
    steps = np.asarray(trace.steps)
    invalid = np.asarray(trace.invalid)
    active = np.asarray(trace.employee_active).astype(bool)
    valid = np.asarray(trace.employee_valid).astype(bool)
    decisions = int(active.sum())
    invalid_decisions = int((active & ~valid).sum())
    return {
        "attempts": int(steps.sum()),
        "invalid_attempts": int(invalid.sum()),
        "invalid_per_attempt": _rate(invalid.sum(), steps.sum()),
        "decisions": decisions,
        "invalid_decisions": invalid_decisions,
        "invalid_per_decision": _rate(invalid_decisions, decisions),
    }


def bucket_name(low: int, high: int | None) -> str:
    return f"{low}+" if high is None else f"{low}-{high}"


def success_by_plan_length(success, plan_length, buckets=PLAN_BUCKETS) -> dict:
    """{bucket: {"games", "success"}} for per-game `success` [B] and the planner's plan
    length [B] (-1 or 0: the planner found no plan, reported as "no_plan"); lengths below
    the first bucket are reported as "shorter". A bucket without games has success None."""
    success = np.asarray(success).astype(bool).reshape(-1)
    length = np.asarray(plan_length).reshape(-1)
    if success.shape != length.shape:
        raise ValueError(f"success_by_plan_length: success {success.shape} and plan_length "
                         f"{length.shape} must have one entry per game")  # fmt: skip
    out = {}

    def row(mask):
        return {"games": int(mask.sum()), "success": _rate(success[mask].sum(), mask.sum())}

    planned = length > 0
    for low, high in buckets:
        upper = np.inf if high is None else high
        out[bucket_name(low, high)] = row(planned & (length >= low) & (length <= upper))
    out["shorter"] = row(planned & (length < buckets[0][0]))
    out["no_plan"] = row(~planned)
    return out


def plan_lengths(world, tasks, max_steps: int = 64) -> np.ndarray:
    """[B] the expert planner's plan length per game from the empty inventory (-1: not
    solved within `max_steps`)."""
    out = jax.jit(jax.vmap(lambda task: rollout_plan(world, task, max_steps)))(tasks)
    return np.where(np.asarray(out.solved), np.asarray(out.length), -1)


def proposal_flags(trace) -> dict[str, np.ndarray]:
    """[B, S] masks of the proposals made: unparseable, already held, repeated."""
    active = np.asarray(trace.active).astype(bool)
    ok = np.asarray(trace.ok).astype(bool)
    tokens = np.asarray(trace.tokens)
    parsed = active & ok
    # same[b, i, j]: proposals i and j of game b are the same text.
    same = np.all(tokens[:, :, None, :] == tokens[:, None, :, :], axis=-1)
    earlier = np.tril(np.ones(same.shape[1:], bool), k=-1)  # [j, i]: i < j
    repeated = parsed & np.any(same.transpose(0, 2, 1) & earlier & parsed[:, None, :], axis=-1)
    return {
        "unparseable": active & ~ok,
        "already_held": np.asarray(trace.already_held).astype(bool) & parsed,
        "repeated": repeated,
    }


def proposal_report(trace) -> dict:
    """Counts and shares (of the proposals made) of the bad proposals of `proposal_flags`;
    a proposal can be both already held and repeated."""
    proposals = int(np.asarray(trace.active).sum())
    out = {"proposals": proposals}
    for name, mask in proposal_flags(trace).items():
        out[name] = int(mask.sum())
        out[f"{name}_share"] = _rate(mask.sum(), proposals)
    return out


def set_report(trace, plan_length=None) -> dict:
    """The three reports of one evaluated set (the plan-length one when lengths are given)."""
    out = {"invalid": invalid_rates(trace), "proposals": proposal_report(trace)}
    if plan_length is not None:
        out["success_by_plan_length"] = success_by_plan_length(trace.success, plan_length)
    return out


def instance_keys(goals, commands) -> list[tuple]:
    """Per game its task instance: the goal and the set of its commands (slot order and
    padding ignored), as `data.demos.split_by_task` groups trajectories."""
    commands = np.asarray(commands)
    return [(int(g), tuple(sorted(int(c) for c in row if c >= 0)))
            for g, row in zip(np.asarray(goals).reshape(-1), commands, strict=True)]  # fmt: skip


def goal_coverage(success, goals, commands, train_goals) -> dict:
    """Success split by whether each game's goal is in `train_goals` (a set of item
    indices), and counted over distinct task instances: {"instances", "most_games_of_one_
    instance", "instance_weighted_success" (each instance's games averaged, then the
    instances), "seen" / "unseen": {"games", "instances", "success"}}."""
    success = np.asarray(success).astype(bool).reshape(-1)
    keys = instance_keys(goals, commands)
    if success.size != len(keys):
        raise ValueError(f"goal_coverage: {success.size} outcomes for {len(keys)} games")
    by_instance: dict[tuple, list[bool]] = {}
    for s, k in zip(success, keys, strict=True):
        by_instance.setdefault(k, []).append(bool(s))
    seen = np.array([k[0] in train_goals for k in keys], bool)

    def part(mask) -> dict:
        return {"games": int(mask.sum()),
                "instances": len({k for k, m in zip(keys, mask, strict=True) if m}),
                "success": _rate(success[mask].sum(), mask.sum())}  # fmt: skip

    return {
        "instances": len(by_instance),
        "most_games_of_one_instance": max((len(v) for v in by_instance.values()), default=0),
        "instance_weighted_success": (
            float(np.mean([np.mean(v) for v in by_instance.values()])) if by_instance else None
        ),
        "seen": part(seen),
        "unseen": part(~seen),
    }
