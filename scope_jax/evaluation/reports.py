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
  whole into one split, ~50 copies of one task);
* `planner_steps_per_subgoal` / `subgoal_fit`: whether a decomposition's true subgoals fit
  the agent's budget (a subgoal within one employee episode's steps, a game within the
  manager's proposals), per plan-length bucket of the demonstrations;
* `budget_use`: how the agent's failed games spent the manager's proposals;
* `proposal_kinds` / `kind_shares`: each proposal of a game by what became of it, an
  unreached one by how many steps the planner takes to hold it from there
  (`planner.steps_to_hold`): within one employee episode (the employee's miss), beyond
  one, or never; and whether the planner's way to the goal needs it at all.
"""

from __future__ import annotations

import jax
import numpy as np

from scope_jax.data.demos import instance_rows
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


# The buckets' names, shortest plans first: the keys of `success_by_plan_length`.
PLAN_BUCKET_NAMES: tuple[str, ...] = tuple(bucket_name(*b) for b in PLAN_BUCKETS)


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
    for name, mask in _bucket_masks(length, buckets).items():
        out[name] = row(planned & mask)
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


def _bucket_masks(length, buckets=PLAN_BUCKETS):
    """{bucket name: [N] mask} of the plan lengths in each bucket (the last unbounded)."""
    length = np.asarray(length).reshape(-1)
    return {bucket_name(low, high): (length >= low) & (length <= (np.inf if high is None
                                                                  else high))
            for low, high in buckets}  # fmt: skip


def planner_steps_per_subgoal(injected, length, boundaries, exists):
    """([S] planner steps, [S, K] planner steps of each true subgoal) of S demonstrations.

    `injected` [S, T] marks the random actions the data pipeline mixes into a demonstration,
    `length` [S] its steps; `boundaries` [S, K] the paper's i_k (the state index, i.e. the
    count of actions taken, at which subgoal k is first held; -1: never reached) and
    `exists` [S, K] the subgoal slots in use (`SubgoalSet.padded`). Subgoal k spans the
    actions from the last reached boundary before it (0 for the first) to i_k; only the
    planner's actions count, as the employee needs those and not the injected ones. A
    subgoal never reached, or already held when the previous one is, spans 0 steps."""
    injected = np.asarray(injected).astype(bool)
    length = np.asarray(length).reshape(-1).astype(np.int64)
    boundaries = np.asarray(boundaries).astype(np.int64)
    exists = np.asarray(exists).astype(bool)
    s, t = injected.shape
    planner = ~injected & (np.arange(t)[None, :] < length[:, None])
    # before[b, i]: planner actions among the first i actions of demonstration b.
    before = np.concatenate([np.zeros((s, 1), np.int64), np.cumsum(planner, axis=1)], axis=1)
    reached = exists & (boundaries >= 0)
    at = np.take_along_axis(before, np.clip(np.where(reached, boundaries, 0), 0, t), axis=1)
    # The start of subgoal k: the count at the last reached boundary before it.
    start = np.maximum.accumulate(np.where(reached, at, 0), axis=1)
    start = np.concatenate([np.zeros((s, 1), np.int64), start[:, :-1]], axis=1)
    return planner.sum(axis=1), np.where(reached, at - start, 0)


def subgoal_fit(plan_steps, segments, n_subgoals, rollout_steps: int, subgoal_budget: int,
                buckets=PLAN_BUCKETS) -> dict:  # fmt: skip
    """{bucket: figures} of how one decomposition's true subgoals fit the agent's budget,
    the demonstrations bucketed by their planner steps: "demos"; "subgoals" (mean per
    demonstration); "over_budget" (share with more subgoals than the manager may propose);
    "too_long" (share with a subgoal spanning more planner steps than one employee episode
    takes); "longest" (mean over demonstrations of their longest subgoal's steps). From
    `planner_steps_per_subgoal`'s output and the decomposition's [S] subgoal counts."""
    segments = np.asarray(segments)
    n_subgoals = np.asarray(n_subgoals).reshape(-1)
    longest = segments.max(axis=1) if segments.shape[1] else np.zeros(len(n_subgoals), int)
    out = {}
    for name, mask in _bucket_masks(plan_steps, buckets).items():
        demos = int(mask.sum())
        out[name] = {
            "demos": demos,
            "subgoals": float(n_subgoals[mask].mean()) if demos else None,
            "over_budget": _rate((n_subgoals[mask] > subgoal_budget).sum(), demos),
            "too_long": _rate((longest[mask] > rollout_steps).sum(), demos),
            "longest": float(longest[mask].mean()) if demos else None,
        }
    return out


def budget_use(success, subgoals, reached, plan_length, subgoal_budget: int,
               buckets=PLAN_BUCKETS) -> dict:  # fmt: skip
    """{bucket: figures} of how an agent's games used the manager's proposals, per bucket of
    the planner's plan length: "games", "success", "failed"; of the failed games, the share
    that made every proposal the budget allows and reached every one ("budget_spent": the
    manager ran out of proposals, not the employee of steps) and the mean number of
    proposals they reached ("reached"). Per game: solved, proposals made, proposals
    reached (the evaluation's per-game rows)."""
    success = np.asarray(success).astype(bool).reshape(-1)
    subgoals, reached = np.asarray(subgoals).reshape(-1), np.asarray(reached).reshape(-1)
    spent = (subgoals >= subgoal_budget) & (reached == subgoals)
    out = {}
    for name, mask in _bucket_masks(plan_length, buckets).items():
        failed = mask & ~success
        out[name] = {
            "games": int(mask.sum()),
            "success": _rate(success[mask].sum(), mask.sum()),
            "failed": int(failed.sum()),
            "budget_spent": _rate(spent[failed].sum(), failed.sum()),
            "reached": float(reached[failed].mean()) if failed.any() else None,
        }
    return out


def lost_to(success, other_success, subgoals, reached, plan_length, subgoal_budget: int,
            stalled_at: int = 2, buckets=PLAN_BUCKETS) -> dict:  # fmt: skip
    """{bucket: figures} of the games another agent solves and this one loses, on the same
    games in the same order, per bucket of the planner's plan length: "games", "lost" (the
    count of such games), "won" (the reverse: this one solves, the other loses), and of
    the lost games the share where this agent made every proposal the budget allows
    ("all_proposals") and the share where it reached at most `stalled_at` of them
    ("stalled")."""
    success = np.asarray(success).astype(bool).reshape(-1)
    other = np.asarray(other_success).astype(bool).reshape(-1)
    if other.shape != success.shape:
        raise ValueError(f"lost_to: {success.shape[0]} games against {other.shape[0]}")
    subgoals, reached = np.asarray(subgoals).reshape(-1), np.asarray(reached).reshape(-1)
    lost, won = other & ~success, success & ~other
    out = {}
    for name, mask in _bucket_masks(plan_length, buckets).items():
        here = mask & lost
        out[name] = {
            "games": int(mask.sum()),
            "lost": int(here.sum()),
            "won": int((mask & won).sum()),
            "all_proposals": _rate((subgoals[here] >= subgoal_budget).sum(), here.sum()),
            "stalled": _rate((reached[here] <= stalled_at).sum(), here.sum()),
        }
    return out


PROPOSAL_KINDS = ("unparseable", "already_held", "reached", "missed_within_reach",
                  "missed_beyond_reach", "missed_unmakeable")  # fmt: skip


def proposal_kinds(active, ok, reached, already_held, distance, employee_steps: int, tokens,
                   counts_before, counts_after, way=None) -> dict[str, np.ndarray]:  # fmt: skip
    """[B, S] masks of the proposals made, one `PROPOSAL_KINDS` kind each, and flags.

    Kinds: unparseable; already held when made (parsed); reached; and a parsed proposal
    not reached, by `distance` ([B, S] planner steps from the proposal's start until its
    subgoal is held, -1 never; `planner.steps_to_hold`): *within reach*
    (1..employee_steps: the planner would hold it within one episode, so the employee
    missed it), *beyond reach* (more steps than an episode has: the proposal is too big),
    *unmakeable* (not within the distance's step limit, or not from the task's commands).
    Flags over the same proposals: "repeats_a_miss" (the same text as the previous
    proposal, which parsed and was not reached), "changed_nothing" (the inventory after
    its episode, `counts_after` [B, S, I], is the one before, `counts_before`), and with
    `way` ([B, S] planner steps along the way to the goal, -1 never;
    `planner.steps_to_subgoal`) "off_the_way" (parsed, and the planner's way to the goal
    never holds it: not needed for the goal by that route)."""
    active = np.asarray(active).astype(bool)
    ok = np.asarray(ok).astype(bool) & active
    reached = np.asarray(reached).astype(bool) & ok
    held = np.asarray(already_held).astype(bool) & ok
    distance = np.asarray(distance)
    missed = ok & ~reached & ~held
    kinds = {
        "unparseable": active & ~ok,
        "already_held": held,
        "reached": reached & ~held,
        "missed_within_reach": missed & (distance >= 0) & (distance <= employee_steps),
        "missed_beyond_reach": missed & (distance > employee_steps),
        "missed_unmakeable": missed & (distance < 0),
    }
    tokens = np.asarray(tokens)
    same_as_previous = np.zeros_like(active)
    same_as_previous[:, 1:] = np.all(tokens[:, 1:] == tokens[:, :-1], axis=-1)
    previous_missed = np.zeros_like(active)
    previous_missed[:, 1:] = (ok & ~reached)[:, :-1]
    unchanged = np.all(np.asarray(counts_before) == np.asarray(counts_after), axis=-1)
    flags = {
        "repeats_a_miss": ok & same_as_previous & previous_missed,
        "changed_nothing": ok & unchanged,
    }
    if way is not None:
        flags["off_the_way"] = ok & (np.asarray(way) < 0)
    return kinds | flags


def kind_shares(kinds: dict[str, np.ndarray], games, distance=None, valid_steps=None) -> dict:
    """Over the proposals of the selected `games` ([B] mask): the count and share of each
    kind and flag of `proposal_kinds`, and the kind of each game's first proposal that was
    not reached ("first_miss": counts over the games; "none" when every one was). With
    `distance` ([B, S], as given to `proposal_kinds`) and `valid_steps` ([B, S] valid
    actions in each proposal's episode), of the misses within reach: how many planner
    steps away they were ("within_reach_distance": {steps: count}) and how many episodes
    took no valid action at all ("within_reach_no_valid_action")."""
    games = np.asarray(games).astype(bool)
    made = sum(kinds[k] for k in PROPOSAL_KINDS).astype(bool)[games]
    out = {"games": int(games.sum()), "proposals": int(made.sum())}
    for name, mask in kinds.items():
        out[name] = int(mask[games].sum())
        out[f"{name}_share"] = _rate(mask[games].sum(), made.sum())
    not_reached = [k for k in PROPOSAL_KINDS if k != "reached"]
    first = {k: 0 for k in not_reached} | {"none": 0}
    missed = np.stack([kinds[k] for k in not_reached])  # [K, B, S]
    for g in np.flatnonzero(games):
        at = np.flatnonzero(missed[:, g].any(axis=0))
        first[not_reached[int(np.argmax(missed[:, g, at[0]]))] if at.size else "none"] += 1
    out["first_miss"] = first
    within = kinds["missed_within_reach"] & games[:, None]
    if distance is not None:
        steps, counts = np.unique(np.asarray(distance)[within], return_counts=True)
        out["within_reach_distance"] = {int(a): int(n) for a, n in zip(steps, counts, strict=True)}
    if valid_steps is not None:
        out["within_reach_no_valid_action"] = int((within & (np.asarray(valid_steps) == 0)).sum())
    return out


def set_report(trace, plan_length=None) -> dict:
    """The three reports of one evaluated set (the plan-length one when lengths are given)."""
    out = {"invalid": invalid_rates(trace), "proposals": proposal_report(trace)}
    if plan_length is not None:
        out["success_by_plan_length"] = success_by_plan_length(trace.success, plan_length)
    return out


def instance_keys(goals, commands, width: int | None = None) -> list[tuple]:
    """Per game its task instance, `(goal, commands...)`: the row `data.demos.
    instance_rows` gives it, as `data.demos.split_by_task` groups trajectories (slot order
    and padding ignored). `width`: pad to it, so that keys of command tables of other
    widths compare (default: the table's own)."""
    return [tuple(int(v) for v in row) for row in instance_rows(goals, commands, width)]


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
