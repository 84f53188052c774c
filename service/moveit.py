"""MoveIt's words on the wire (ARCHITECTURE.md §7, "Coming from MoveIt"): the answer's
`error_code` as a moveit_msgs/MoveItErrorCodes value, and the request fields of
moveit_msgs/MotionPlanRequest that mean the same as one of ours.

A MotionPlanRequest leaves a field it does not set at 0, and MoveIt reads 0 as "not set": the
aliases do the same (0 = the service's default), so a converted message plans as MoveIt
would, with the limits at 100 % unless it scales them.
"""
from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field
from pydantic_core import InitErrorDetails

# Each status as moveit_msgs/MoveItErrorCodes says it (the answer's error_code.val)
MOVEIT_ERROR_CODES = {"SUCCESS": 1, "NO_VALID_TRAJECTORY": -1, "TIMED_OUT": -6, "START_IN_COLLISION": -10,
                      "GOAL_IN_COLLISION": -12, "START_OUT_OF_LIMITS": -26, "GOAL_OUT_OF_LIMITS": -27,
                      "NO_IK_SOLUTION": -31}
# ... and MoveIt's own name for it
MOVEIT_ERROR_NAMES = {"SUCCESS": "SUCCESS", "NO_VALID_TRAJECTORY": "PLANNING_FAILED", "TIMED_OUT": "TIMED_OUT",
                      "START_IN_COLLISION": "START_STATE_IN_COLLISION", "GOAL_IN_COLLISION": "GOAL_IN_COLLISION",
                      "START_OUT_OF_LIMITS": "START_STATE_INVALID", "GOAL_OUT_OF_LIMITS": "GOAL_STATE_INVALID",
                      "NO_IK_SOLUTION": "NO_IK_SOLUTION"}

# MotionPlanRequest field -> the field of ours it stands for (a path into the body)
ALIASES = {"max_velocity_scaling_factor": ("limits", "velocity_scale"),
           "max_acceleration_scaling_factor": ("limits", "acceleration_scale"),
           "allowed_planning_time": ("timeout_s",)}

ScalingFactor = Annotated[float, Field(allow_inf_nan=False, ge=0, le=1)]
PlanningTime = Annotated[float, Field(allow_inf_nan=False, ge=0, le=3600.0)]


class ErrorCodeOut(BaseModel):
    """moveit_msgs/MoveItErrorCodes: {"val": int}."""

    model_config = ConfigDict(frozen=True)

    val: int = Field(description="SUCCESS 1, PLANNING_FAILED -1, TIMED_OUT -6, START_STATE_IN_COLLISION -10, "
                                 "GOAL_IN_COLLISION -12, START_STATE_INVALID -26, GOAL_STATE_INVALID -27, "
                                 "NO_IK_SOLUTION -31")


def error_code_out(status: str) -> ErrorCodeOut:
    return ErrorCodeOut(val=MOVEIT_ERROR_CODES[status])


def _given(data: dict, path: tuple[str, ...], alias: bool = False) -> bool:
    """Whether the field at `path` is set; an alias at MoveIt's 0 is not ("not set" there)."""
    node: Any = data
    for key in path:
        if not isinstance(node, dict) or node.get(key) is None:
            return False
        node = node[key]
    return not (alias and isinstance(node, (int, float)) and not isinstance(node, bool) and node == 0)


def alias_conflicts(data: Any) -> list[InitErrorDetails]:
    """A 422 on each MoveIt alias given together with the field it stands for."""
    if not isinstance(data, dict):
        return []
    return [InitErrorDetails(type="value_error", loc=(alias,), input=data[alias],
                             ctx={"error": f"give either {'.'.join(ours)} or {alias} (its MoveIt name), not both"})
            for alias, ours in ALIASES.items() if _given(data, (alias,), alias=True) and _given(data, ours)]


def or_alias(alias: float | None, ours: Any) -> Any:
    """Our field's value, or the alias's where it is set (MoveIt's 0 = not set)."""
    return alias if alias else ours


def moveit_field(body: Any, field: str) -> str:
    """The name the client used for `field`: its MoveIt alias where the body gave that instead."""
    for alias, ours in ALIASES.items():
        if field == ".".join(ours) and getattr(body, alias, None):
            return alias
    return field
