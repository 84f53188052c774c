"""Wire schemas of the HTTP contract (ARCHITECTURE.md §7) and the one place where they are mapped onto
the core records of `models.requests` and back.

Validation here is complete for everything that does not need a robot: types (strict: no
"1.0" strings for numbers, no booleans for integers), finite numbers, ranges, list lengths,
unknown fields (rejected). What needs the robot, the scene or the model (dimensions, limits,
the card's defaults) is checked once, by `models.resolve.resolve_request`, before the request
is queued.
"""
from __future__ import annotations

import math
from typing import Annotated, Any, Literal, Union

import orjson
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import InitErrorDetails

from flowmp.models.card import ModelCard, card_to_json
from flowmp.models.requests import (FallbackMode, GoalPose, Guidance, Limits, ModelInfo, PlanRequest, PlanResult, PlanStatus,
                                    RankingWeights, ReturnMode, Solver, StageTimings)
from flowmp.models.oriented import Cylinder, unit_quaternion
from flowmp.models.robots import get_robot, robot_names
from flowmp.models.scenes import Box, Obstacle, Sphere

from .moveit import ErrorCodeOut, PlanningTime, ScalingFactor, alias_conflicts, error_code_out, or_alias
from .trajectories import RejectionOut, SplineOut, TrajectoryOut, trajectory_out, trajectory_payload  # noqa: F401 - part of the wire

MAX_DOF = 64              # no robot has more joints; bounds list lengths before the robot is known
MAX_OBSTACLES = 512
MAX_COORDINATE = 1e6      # |obstacle coordinates| and sizes (m); beyond this float32 guidance overflows
MAX_DURATION_S = 1e5
MAX_TIMEOUT_S = 3600.0
MAX_SEED = 2**64 - 1      # torch.Generator.manual_seed takes unsigned 64-bit seeds
MAX_ERROR_ITEMS = 50     # detail items in one error answer (schemas.capped)
MAX_GUIDANCE = 100.0      # lambda is a speed per unit flow time: 1 is good, 5 already harmful (ARCHITECTURE.md §4); from
                          # ~1e3 on, samples leave the workspace by orders of magnitude and verification breaks down

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(allow_inf_nan=False, ge=0)]
Weight = Annotated[float, Field(allow_inf_nan=False, ge=0, le=MAX_GUIDANCE)]
Positive = Annotated[float, Field(allow_inf_nan=False, gt=0)]
Scale = Annotated[float, Field(allow_inf_nan=False, gt=0, le=1)]
Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Extent = Annotated[float, Field(allow_inf_nan=False, gt=0, le=MAX_COORDINATE)]
Configuration = Annotated[list[Finite], Field(min_length=1, max_length=MAX_DOF)]
PerAxis = Annotated[list[Positive], Field(min_length=1, max_length=MAX_DOF)]
Center = Annotated[list[Coordinate], Field(min_length=1, max_length=MAX_DOF)]
# [x, y, z, w] (ROS order), normalised when its norm is within 1e-3 of 1, refused otherwise;
# 3-D only, which models.resolve checks (the workspace's dimension comes with the robot)
Quaternion = Annotated[list[Finite], Field(min_length=4, max_length=4), AfterValidator(lambda q: list(unit_quaternion(q)))]


class _Wire(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)


# --- request -----------------------------------------------------------------------------

class SphereIn(_Wire):
    type: Literal["sphere"]
    center: Center
    radius: Extent


class BoxIn(_Wire):
    """A box; `size` holds the full edge lengths along its own axes, `orientation` (3-D only)
    the unit quaternion [x, y, z, w] of those axes (default: axis-aligned)."""

    type: Literal["box"]
    center: Center
    size: Annotated[list[Extent], Field(min_length=1, max_length=MAX_DOF)]
    orientation: Quaternion | None = None

    @model_validator(mode="after")
    def _same_dimension(self) -> "BoxIn":
        if len(self.size) != len(self.center):
            raise ValueError(f"size needs one edge length per center coordinate ({len(self.center)}), "
                             f"got {len(self.size)}")
        return self


class CylinderIn(_Wire):
    """A solid cylinder (3-D only) along its own z axis, as ROS's SolidPrimitive CYLINDER:
    `length` long, centred at `center`; `orientation` [x, y, z, w] (default: along world z)."""

    type: Literal["cylinder"]
    center: Center
    radius: Extent
    length: Extent
    orientation: Quaternion | None = None


ObstacleIn = Annotated[Union[SphereIn, BoxIn, CylinderIn], Field(discriminator="type")]


class GuidanceIn(_Wire):
    """Guidance weights; omitted ones take the model card's defaults."""

    collision: Weight | None = None
    smoothness: Weight | None = None
    prior: Weight | None = None
    start_fraction: NonNegative | None = Field(None, description="guidance acts for flow time t >= this")


class LimitsIn(_Wire):
    """Scaling factors in (0, 1] on the robot's limits, or explicit per-axis limits (which win)."""

    velocity_scale: Scale = 1.0
    acceleration_scale: Scale = 1.0
    jerk_scale: Scale = 1.0
    max_velocity: PerAxis | None = None
    max_acceleration: PerAxis | None = None
    max_jerk: PerAxis | None = None


class RankingIn(_Wire):
    """Cost of a valid trajectory (lower ranks first): duration * T + length * path length +
    jerk * normalised jerk (sqrt(T^5 / (2 D^2) int |jerk|^2 dt), ~19 for a minimum-jerk line)."""

    duration: NonNegative = 1.0
    length: NonNegative = 0.0
    jerk: NonNegative = 0.02


class ToleranceIn(_Wire):
    """How near the hand must come to a goal pose: metres, and radians of rotation."""

    position: Annotated[float, Field(allow_inf_nan=False, gt=0, le=1.0)] = 1e-3
    orientation: Annotated[float, Field(allow_inf_nan=False, gt=0, le=math.pi)] = 1e-2


class GoalPoseIn(_Wire):
    """A goal for the Panda's hand (`panda_hand`) in the base frame, instead of `goal`."""

    position: Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
    orientation: Quaternion
    tolerance: ToleranceIn = ToleranceIn()


class PlanRequestIn(_Wire):
    """Body of POST /plan (ARCHITECTURE.md §7)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "robot": "point_mass_2d", "scene": "simple2d", "start": [-0.9, -0.9], "goal": [0.9, 0.9],
        "obstacles": [{"type": "sphere", "center": [0.0, 0.0], "radius": 0.1}],
        "num_trajectories": 8, "seed": 0}]})

    robot: Annotated[str, Field(min_length=1, max_length=64,
                                description=f"a registered robot: {' | '.join(robot_names())} (GET /robots)")]
    start: Configuration
    goal: Configuration | None = Field(None, description="the goal configuration; required unless goal_pose is given")
    goal_pose: GoalPoseIn | None = Field(None, description="the panda's hand pose instead of goal (the planner solves "
                                                           "its inverse kinematics)")
    scene: Annotated[str, Field(min_length=1, max_length=64)] | None = Field(
        None, description="a named scene: selects that scene's model and adds its obstacles")
    model: Annotated[str, Field(min_length=1, max_length=128)] | None = Field(
        None, description="a checkpoint id from GET /models (overrides the choice from robot and scene)")
    obstacles: Annotated[list[ObstacleIn], Field(max_length=MAX_OBSTACLES)] = []
    num_trajectories: Annotated[int, Field(ge=1, le=256)] = 25
    length: Annotated[int, Field(ge=8, le=1024, description="waypoints returned")] = 64
    dt: Annotated[float, Field(allow_inf_nan=False, ge=1e-4, le=MAX_DURATION_S)] | None = Field(
        None, description="seconds: return waypoints at this fixed rate instead of `length` evenly spaced ones; each "
                          "duration is rounded up to whole steps, the last waypoint at it (not with `length`)")
    steps: Annotated[int, Field(ge=1, le=200)] | None = Field(None, description="default: the model card's")
    solver: Literal["rk4", "midpoint", "euler"] | None = Field(None, description="default: the model card's")
    guidance: GuidanceIn = GuidanceIn()
    limits: LimitsIn = LimitsIn()
    polish_iterations: Annotated[int, Field(ge=0, le=500)] | None = Field(
        None, description="default: the model card's; 0 turns polish off")
    duration: Annotated[float, Field(allow_inf_nan=False, gt=0, le=MAX_DURATION_S)] | None = Field(
        None, description="seconds; null: the shortest duration within the limits")
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] | None = Field(
        None, description="same request + seed = same answer on the same device")
    return_mode: Literal["valid", "all", "best"] = Field("valid", alias="return")
    timeout_s: Annotated[float, Field(allow_inf_nan=False, gt=0, le=MAX_TIMEOUT_S)] | None = None
    min_valid: Annotated[int, Field(ge=0, le=256)] = Field(
        1, description="fewer valid trajectories from the field than this -> the fallback stage runs (0: never needed)")
    fallback: Literal["auto", "never"] = Field(
        "auto", description="auto: a sampling-based planner (RRT-Connect) supplies paths through the same finish "
                            "when the field gives fewer than min_valid valid trajectories and the deadline allows; "
                            "never: the field alone")
    ranking: RankingIn = RankingIn()
    # moveit_msgs/MotionPlanRequest's names (service.moveit): 0 = not set, as in MoveIt
    max_velocity_scaling_factor: ScalingFactor | None = Field(None, description="MoveIt's name of limits.velocity_scale")
    max_acceleration_scaling_factor: ScalingFactor | None = Field(
        None, description="MoveIt's name of limits.acceleration_scale")
    allowed_planning_time: PlanningTime | None = Field(None, description="MoveIt's name of timeout_s (seconds)")

    @model_validator(mode="wrap")
    @classmethod
    def _one_goal(cls, data: Any, handler) -> "PlanRequestIn":
        """Exactly one of goal and goal_pose (a missing goal is reported with the other field
        errors), of length and dt, and of a field and its MoveIt alias."""
        both = neither = False
        if isinstance(data, dict):
            given = [data.get(k) is not None for k in ("goal", "goal_pose")]
            both, neither = all(given), not any(given)
        extra = ([InitErrorDetails(type="missing", loc=("goal",), input=data)] if neither else
                 [InitErrorDetails(type="value_error", loc=("goal_pose",), input=data.get("goal_pose"),
                                   ctx={"error": "give either goal (a configuration) or goal_pose, not both"})]
                 if both else [])
        if isinstance(data, dict) and data.get("dt") is not None and data.get("length") is not None:
            extra.append(InitErrorDetails(type="value_error", loc=("dt",), input=data["dt"], ctx={
                "error": "give either length (a number of waypoints) or dt (a fixed rate), not both"}))
        extra += alias_conflicts(data)
        try:
            body = handler(data)
        except ValidationError as exc:
            if not extra:
                raise
            found = [InitErrorDetails(type=e["type"], loc=e["loc"], input=e.get("input"), ctx=e.get("ctx", {}))
                     for e in exc.errors()]
            raise ValidationError.from_exception_data(cls.__name__, found + extra) from None
        if extra:
            raise ValidationError.from_exception_data(cls.__name__, extra)
        return body


# --- response ----------------------------------------------------------------------------

class _Out(BaseModel):
    model_config = ConfigDict(frozen=True)


class ModelInfoOut(_Out):
    id: str
    robot: str
    scene: str | None
    sha256: str


class TimingOut(_Out):
    """Milliseconds per stage (models.requests.StageTimings)."""

    sampling: float = Field(description="the motion field's integration alone")
    polish: float = Field(description="fit and polish of the samples")
    smoothing: float = Field(0.0, description="the jerk-minimising pass after the polish")
    verification: float = Field(description="timing, Coal collision check, Ruckig limits, ranking")
    timing: float = Field(0.0, description="of verification: retiming along the path and the time scaling")
    collision: float = Field(0.0, description="of verification: the Coal collision check")
    limits: float = Field(0.0, description="of verification: the Ruckig limit check")
    fallback: float = Field(0.0, description="the fallback stage (RRT-Connect, field redraws and their finish); "
                                             "0 when it did not run")
    ik: float = Field(0.0, description="the inverse kinematics of a goal_pose; 0 for a goal configuration")
    total: float = Field(description="the whole request in the planner, set-up and checks included")


PlanStatusOut = Literal["SUCCESS", "NO_VALID_TRAJECTORY", "START_IN_COLLISION", "GOAL_IN_COLLISION",
                        "START_OUT_OF_LIMITS", "GOAL_OUT_OF_LIMITS", "TIMED_OUT", "NO_IK_SOLUTION"]


class PlanResponse(_Out):
    status: PlanStatusOut
    error_code: ErrorCodeOut = Field(description="the status as moveit_msgs/MoveItErrorCodes (service.moveit)")
    planning_time: float = Field(description="seconds the planner spent (timing_ms.total / 1000), as MoveIt's")
    best: int | None = Field(description="index into trajectories of the best valid one")
    trajectories: list[TrajectoryOut]
    num_sampled: int
    num_valid: int
    model: ModelInfoOut
    timing_ms: TimingOut
    request_id: str


class HealthResponse(_Out):
    status: Literal["ok", "degraded"]
    device: str
    models: list[str]
    version: str
    ready: bool = Field(description="false while the models load (POST /plan answers 503)")
    errors: list[str] = Field(description="why the service is degraded")


class ReadyResponse(_Out):
    ready: Literal[True]
    models: list[str] = Field(description="the models POST /plan serves")


class ModelCardOut(BaseModel):
    """A checkpoint's card (models.card.ModelCard) with a training summary instead of the
    training history; the card's other keys pass through as they are written."""

    model_config = ConfigDict(extra="allow")

    id: str
    robot: str
    scene: str | None = None
    sha256: str
    recommended: dict[str, Any] = Field(description="the sampler settings a request gets when it names none")
    training: dict[str, Any] = Field(description="time_s, best_step, val_loss, parameters, train_size")


class ModelsResponse(_Out):
    models: list[ModelCardOut]


class ErrorItem(_Out):
    field: str | None = Field(description="the offending request field, e.g. 'start' or 'obstacles[0].radius'")
    reason: str
    type: str | None = None
    loc: list[str | int] | None = None


class ErrorResponse(_Out):
    detail: list[ErrorItem]
    request_id: str | None = None


# --- mapping: wire <-> core (the only place) ---------------------------------------------

def _quaternion(values: list[float] | None) -> tuple[float, float, float, float] | None:
    return None if values is None else tuple(values)


def _obstacle(o: SphereIn | BoxIn | CylinderIn) -> Obstacle:
    if isinstance(o, SphereIn):
        return Sphere(tuple(o.center), o.radius)
    if isinstance(o, CylinderIn):
        return Cylinder(tuple(o.center), o.radius, o.length, _quaternion(o.orientation))
    return Box(tuple(o.center), tuple(o.size), _quaternion(o.orientation))


def _tuple_or_none(values: list[float] | None) -> tuple[float, ...] | None:
    return None if values is None else tuple(values)


def _goal_pose(pose: GoalPoseIn | None) -> GoalPose | None:
    if pose is None:
        return None
    return GoalPose(tuple(pose.position), tuple(pose.orientation), pose.tolerance.position, pose.tolerance.orientation)


def to_plan_request(body: PlanRequestIn) -> PlanRequest:
    g, lim = body.guidance, body.limits
    return PlanRequest(
        robot=body.robot,
        start=tuple(body.start),
        goal=_tuple_or_none(body.goal),
        goal_pose=_goal_pose(body.goal_pose),
        scene=body.scene,
        model=body.model,
        obstacles=tuple(_obstacle(o) for o in body.obstacles),
        num_trajectories=body.num_trajectories,
        length=body.length,
        dt=body.dt,
        steps=body.steps,
        solver=Solver(body.solver) if body.solver is not None else None,
        guidance=Guidance(g.collision, g.smoothness, g.prior, g.start_fraction),
        limits=Limits(or_alias(body.max_velocity_scaling_factor, lim.velocity_scale),
                      or_alias(body.max_acceleration_scaling_factor, lim.acceleration_scale), lim.jerk_scale,
                      _tuple_or_none(lim.max_velocity), _tuple_or_none(lim.max_acceleration),
                      _tuple_or_none(lim.max_jerk)),
        polish_iterations=body.polish_iterations,
        duration=body.duration,
        seed=body.seed,
        return_mode=ReturnMode(body.return_mode),
        timeout_s=or_alias(body.allowed_planning_time, body.timeout_s),
        min_valid=body.min_valid,
        fallback=FallbackMode(body.fallback),
        ranking=RankingWeights(body.ranking.duration, body.ranking.length, body.ranking.jerk),
    )


def model_info_out(info: ModelInfo) -> ModelInfoOut:
    return ModelInfoOut(id=info.id, robot=info.robot, scene=info.scene, sha256=info.sha256)


_TRAINING_SUMMARY = ("time_s", "best_step", "val_loss", "parameters", "train_size")


def model_card_out(card: ModelCard) -> ModelCardOut:
    body = card_to_json(card)
    body["training"] = {k: body["training"][k] for k in _TRAINING_SUMMARY}
    return ModelCardOut.model_validate(body)


def timing_out(timing: StageTimings) -> TimingOut:
    return TimingOut(sampling=timing.sampling, polish=timing.polish, smoothing=timing.smoothing,
                     verification=timing.verification, timing=timing.timing, collision=timing.collision,
                     limits=timing.limits, fallback=timing.fallback, ik=timing.ik, total=timing.total)


def _joint_names(result: PlanResult) -> list[str]:
    return list(get_robot(result.model.robot).joint_names) if result.trajectories else []


def plan_response(result: PlanResult, request_id: str, trajectories: bool = True) -> PlanResponse:
    """The answer as its schema; `trajectories` False leaves their list empty (plan_payload fills it)."""
    joint_names = _joint_names(result) if trajectories else []
    return PlanResponse(
        status=result.status.value,
        error_code=error_code_out(result.status.value),
        planning_time=result.timing_ms.total / 1e3,
        best=result.best,
        trajectories=[trajectory_out(t, joint_names) for t in result.trajectories] if trajectories else [],
        num_sampled=result.num_sampled,
        num_valid=result.num_valid,
        model=model_info_out(result.model),
        timing_ms=timing_out(result.timing_ms),
        request_id=request_id,
    )


def plan_payload(result: PlanResult, request_id: str) -> bytes:
    """`plan_response(...).model_dump_json()`, the same JSON (tests hold them equal), with the
    trajectories' arrays written by orjson straight from numpy: turning 25 x 64 waypoints of
    the Panda's 29 numbers into Python floats for pydantic was 17 of a 24 ms answer."""
    body = plan_response(result, request_id, trajectories=False).model_dump(mode="json")
    joint_names = _joint_names(result)
    body["trajectories"] = [trajectory_payload(t, joint_names) for t in result.trajectories]
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


def timed_out_result(info: ModelInfo, elapsed_ms: float) -> PlanResult:
    """The answer when the service's own deadline (timeout_s) passes before the planner returns."""
    return PlanResult(PlanStatus.TIMED_OUT, None, (), 0, 0, info, StageTimings(total=elapsed_ms))


def error_body(items: list[dict[str, Any]], request_id: str | None) -> dict:
    """The JSON of every non-200 answer: {"detail": [{"field", "reason", ...}], "request_id"}."""
    body = ErrorResponse(detail=[ErrorItem(**i) for i in items], request_id=request_id).model_dump()
    for item in body["detail"]:  # field is always present (null when no field is to blame)
        for key in ("type", "loc"):
            if item[key] is None:
                del item[key]
    return body


def internal_error_item(request_id: str | None) -> dict[str, Any]:
    """The detail item of a 500: a failure of the service itself, logged under the request id."""
    return {"field": None, "reason": f"internal error, logged as request {request_id}; please report it",
            "type": "internal"}


_UNION_TAGS = {"sphere", "box", "cylinder"}


def readable_field(loc: tuple | list) -> str:
    """('body', 'obstacles', 0, 'sphere', 'radius') -> 'obstacles[0].radius'; ('body',) -> 'body'."""
    parts = list(loc)
    if parts and parts[0] == "body":
        parts = parts[1:]
    out = ""
    previous_index = False
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
            previous_index = True
            continue
        if previous_index and p in _UNION_TAGS:  # pydantic names the union member it tried
            previous_index = False
            continue
        out += f".{p}" if out else str(p)
        previous_index = False
    return out or "body"


def capped(items: list[dict[str, Any]], limit: int = MAX_ERROR_ITEMS) -> list[dict[str, Any]]:
    """At most `limit` detail items: the first limit - 1 and one that counts the rest (a body with
    512 bad obstacles would otherwise be answered with a list longer than the body)."""
    if len(items) <= limit:
        return items
    rest = len(items) - (limit - 1)
    return [*items[:limit - 1], {"field": None, "reason": f"... and {rest} more errors", "type": "truncated"}]


def validation_items(errors: list[dict]) -> list[dict]:
    items = []
    for e in errors:
        loc = [p if isinstance(p, (str, int)) else str(p) for p in e.get("loc", ())]
        reason = str(e.get("msg", "invalid value"))
        ctx = e.get("ctx") or {}
        if e.get("type") == "json_invalid" and "error" in ctx:
            reason = f"invalid JSON: {ctx['error']} (at character {loc[-1] if loc else '?'})"
            loc = ["body"]
        items.append({"field": readable_field(loc), "reason": reason, "type": e.get("type"), "loc": loc})
    return items
