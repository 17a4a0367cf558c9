"""The expert planner: `plan_next_action`, `rollout_plan`, `action_to_text`."""

from scope_jax.planning.planner import (
    PLAN_DEPTH,
    PLAN_NODES,
    PlanRollout,
    TaskPlan,
    action_to_text,
    expand,
    plan_action,
    plan_next_action,
    prepare_plan,
    rollout_plan,
    slice_plan,
)

__all__ = [
    "PLAN_DEPTH",
    "PLAN_NODES",
    "PlanRollout",
    "TaskPlan",
    "action_to_text",
    "expand",
    "plan_action",
    "plan_next_action",
    "prepare_plan",
    "rollout_plan",
    "slice_plan",
]
