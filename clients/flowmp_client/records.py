"""Typed records of the client: obstacle helpers to send, and the parsed answers.

Trajectory arrays are numpy: `t` (L,), `q`, `qd`, `qdd`, `qddd` (L, d), float64, in seconds and the
robot's units. Scalars the service cannot write as JSON numbers come back as null and are
restored: min_clearance +inf (no obstacles), limit_ratio +inf (Ruckig failed), cost +inf.
`rejected_by` says why a trajectory is not valid (empty from servers that predate it).
`Trajectory.at_time(t)` evaluates the service's own spline between the waypoints, and
`Trajectory.to_joint_trajectory()` writes a trajectory_msgs/JointTrajectory dict (`ros`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Annotated, Any, Protocol, Sequence, runtime_checkable

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer, WithJsonSchema

from . import ros, spline as _spline

__all__ = ["WireObstacle", "Sphere", "Box", "Cylinder", "GoalPose", "PlanStatus", "Rejection", "Spline",
           "TrajectoryPoint", "Trajectory", "ErrorCode", "ModelInfo", "Timing", "PlanResult", "Health", "ModelCard",
           "RobotInfo", "SceneInfo"]


@runtime_checkable
class WireObstacle(Protocol):
    """What the client sends for an obstacle helper: its wire dict (a new obstacle type is a
    new helper class here, nothing else in the client changes)."""

    def to_dict(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Sphere:
    """A sphere obstacle: `center` in the robot's workspace coordinates, `radius` > 0."""

    center: Sequence[float]
    radius: float

    def to_dict(self) -> dict[str, Any]:
        return {"type": "sphere", "center": [float(c) for c in self.center], "radius": float(self.radius)}


def _orientation(d: dict[str, Any], orientation: Sequence[float] | None) -> dict[str, Any]:
    if orientation is not None:
        d["orientation"] = [float(v) for v in orientation]
    return d


@dataclass(frozen=True)
class Box:
    """A box obstacle: `size` holds the full edge lengths along its own axes; `orientation`
    (3-D only) is the unit quaternion [x, y, z, w] (ROS order) of those axes, None: axis-aligned."""

    center: Sequence[float]
    size: Sequence[float]
    orientation: Sequence[float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return _orientation({"type": "box", "center": [float(c) for c in self.center],
                             "size": [float(s) for s in self.size]}, self.orientation)


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder obstacle (3-D only) along its own z axis, as ROS's SolidPrimitive
    CYLINDER: `length` long, centred at `center`; `orientation` [x, y, z, w], None: along z."""

    center: Sequence[float]
    radius: float
    length: float
    orientation: Sequence[float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return _orientation({"type": "cylinder", "center": [float(c) for c in self.center],
                             "radius": float(self.radius), "length": float(self.length)}, self.orientation)


@dataclass(frozen=True)
class GoalPose:
    """A goal for the Panda's hand (`panda_hand`) instead of a goal configuration: `position`
    (3,) in the base frame, `orientation` a unit quaternion [x, y, z, w] (ROS order), reached
    within `tolerance_position` metres and `tolerance_orientation` radians."""

    position: Sequence[float]
    orientation: Sequence[float]
    tolerance_position: float = 1e-3
    tolerance_orientation: float = 1e-2

    def to_dict(self) -> dict[str, Any]:
        return {"position": [float(v) for v in self.position], "orientation": [float(v) for v in self.orientation],
                "tolerance": {"position": float(self.tolerance_position),
                              "orientation": float(self.tolerance_orientation)}}


class PlanStatus(str, Enum):
    SUCCESS = "SUCCESS"
    NO_VALID_TRAJECTORY = "NO_VALID_TRAJECTORY"
    START_IN_COLLISION = "START_IN_COLLISION"
    GOAL_IN_COLLISION = "GOAL_IN_COLLISION"
    START_OUT_OF_LIMITS = "START_OUT_OF_LIMITS"
    GOAL_OUT_OF_LIMITS = "GOAL_OUT_OF_LIMITS"
    TIMED_OUT = "TIMED_OUT"
    NO_IK_SOLUTION = "NO_IK_SOLUTION"  # no collision-free configuration reaches the goal pose


class Rejection(str, Enum):
    """A check a trajectory failed; `Trajectory.rejected_by` lists them in this order."""

    COLLISION = "collision"   # in collision with an obstacle
    LIMITS = "limits"         # over a velocity / acceleration / jerk limit
    WORKSPACE = "workspace"   # a waypoint outside the robot's position bounds
    ENDPOINTS = "endpoints"   # the ends are not the requested start / goal


def _array(value: Any) -> np.ndarray:
    return np.array(value, dtype=np.float64)  # JSON null (non-finite on the server) -> nan


def _inf_if_null(value: Any) -> Any:
    return math.inf if value is None else value


FloatArray = Annotated[np.ndarray, BeforeValidator(_array), PlainSerializer(lambda a: a.tolist(), return_type=list),
                       WithJsonSchema({"type": "array"})]
Unbounded = Annotated[float, BeforeValidator(_inf_if_null)]


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, extra="ignore", arbitrary_types_allowed=True)


class Spline(_Record):
    """The curve a trajectory's waypoints were sampled from: q(t) = S(t / duration), S the
    clamped B-spline of `degree` with `knots` (n + degree + 1,) and `control_points` (n, d)."""

    degree: int
    knots: FloatArray
    control_points: FloatArray

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Spline):
            return NotImplemented
        return self.degree == other.degree and all(_same_array(getattr(self, k), getattr(other, k))
                                                   for k in ("knots", "control_points"))

    __hash__ = None  # arrays are not hashable


@dataclass(frozen=True)
class TrajectoryPoint:
    """A trajectory's state at time(s) t: q, qd, qdd, qddd (d,) for one time, (K, d) for K."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    qddd: np.ndarray


class Trajectory(_Record):
    duration: float
    joint_names: tuple[str, ...] = ()  # the robot's names of q's columns (servers that predate them: ())
    spline: Spline | None = None  # the exact curve (servers that predate it: None)
    t: FloatArray
    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    collision_free: bool
    min_clearance: Unbounded
    within_limits: bool
    limit_ratio: Unbounded
    cost: Unbounded
    valid: bool
    rejected_by: tuple[Rejection, ...] = ()
    source: str = "field"  # "field" | "fallback" (servers that predate the fallback: "field")
    qddd: FloatArray | None = None  # (L, d) jerks (servers that predate them: None)

    @property
    def dof(self) -> int:
        return int(self.q.shape[1]) if self.q.ndim == 2 else 0

    def at_time(self, t: float | Sequence[float] | np.ndarray) -> TrajectoryPoint:
        """The state at time(s) t (s) on the service's spline, not interpolated between
        waypoints. Outside [0, duration] the robot is at rest at the start or the goal."""
        if self.spline is None:
            raise ValueError("this trajectory has no spline (the service predates it): use its waypoints")
        times = np.asarray(t, dtype=np.float64)
        flat = np.atleast_1d(times)
        if not np.all(np.isfinite(flat)):
            raise ValueError(f"times must be finite, got {t}")
        T = float(self.duration)
        s = np.clip(flat / T, 0.0, 1.0)
        moving = ((flat >= 0.0) & (flat <= T))[:, None]
        knots, control, degree = self.spline.knots, self.spline.control_points, self.spline.degree
        values = [_spline.evaluate(knots, control, degree, s)]
        for k in range(1, 4):
            knots, control, degree = _spline.derivative(knots, control, degree)
            values.append(np.where(moving, _spline.evaluate(knots, control, degree, s) / T ** k, 0.0))
        if times.ndim == 0:
            values = [v[0] for v in values]
        return TrajectoryPoint(times, *values)

    def to_joint_trajectory(self, *, dt: float | None = None, joint_names: Sequence[str] | None = None,
                            frame_id: str = "") -> dict[str, Any]:
        """A trajectory_msgs/JointTrajectory dict (`ros.joint_trajectory`): the returned waypoints,
        or with `dt` (s) points at that rate evaluated on the spline, the last at the duration.
        `joint_names` default: the robot's, as the service names them."""
        names = tuple(joint_names) if joint_names is not None else self.joint_names
        if not names:
            raise ValueError("no joint names: the service predates them, give joint_names")
        if dt is None:
            return ros.joint_trajectory(names, self.t, self.q, self.qd, self.qdd, frame_id)
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        steps = max(1, int(np.ceil(self.duration / dt - 1e-9)))
        times = np.arange(steps + 1) * dt
        times[-1] = self.duration  # the last point at the duration (a shorter last step, if any)
        point = self.at_time(times)
        return ros.joint_trajectory(names, times, point.q, point.qd, point.qdd, frame_id)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Trajectory):
            return NotImplemented
        return all(_same_array(getattr(self, k), getattr(other, k)) if k in _ARRAYS
                   else getattr(self, k) == getattr(other, k) for k in type(self).model_fields)

    __hash__ = None  # arrays are not hashable


def _same_array(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is b
    return np.array_equal(a, b, equal_nan=True)


_ARRAYS = frozenset({"t", "q", "qd", "qdd", "qddd"})


def _error_code(value: Any) -> Any:
    return {"val": value} if isinstance(value, int) and not isinstance(value, bool) else value  # older servers


class ErrorCode(_Record):
    """moveit_msgs/MoveItErrorCodes: `val` (SUCCESS 1, PLANNING_FAILED -1, TIMED_OUT -6, ...)."""

    val: int


class ModelInfo(_Record):
    id: str
    robot: str
    scene: str | None = None
    sha256: str


class Timing(_Record):
    """Milliseconds spent by the service: sampling is the motion field's integration alone,
    polish the fit and polish of its samples (None from servers that predate it, which
    counted it in sampling), verification the timing and checks, total the whole plan."""

    sampling: float
    polish: float | None = None
    verification: float
    fallback: float = 0.0  # the fallback stage; 0 when it did not run (or the server predates it)
    total: float
    # parts (servers that predate them: None): the jerk-minimising pass after the polish, and of
    # verification the retiming and time scaling, the Coal check, the Ruckig check
    smoothing: float | None = None
    timing: float | None = None
    collision: float | None = None
    limits: float | None = None
    ik: float | None = None  # the inverse kinematics of a goal pose (0 for a goal configuration)


class PlanResult(_Record):
    """The answer of POST /plan. `trajectories` are ranked (valid ones by cost first);
    `best_index` is the wire's `best`, `best` the trajectory it points at."""

    status: PlanStatus
    # the status as moveit_msgs/MoveItErrorCodes (None: older servers)
    error_code: Annotated[ErrorCode, BeforeValidator(_error_code)] | None = None
    planning_time: float | None = None  # seconds the planner spent, as MoveIt's (None: older servers)
    best_index: int | None = Field(alias="best")
    trajectories: list[Trajectory]
    num_sampled: int
    num_valid: int
    model: ModelInfo
    timing_ms: Timing
    request_id: str

    @property
    def best(self) -> Trajectory | None:
        if self.best_index is None or not 0 <= self.best_index < len(self.trajectories):
            return None
        return self.trajectories[self.best_index]

    @property
    def succeeded(self) -> bool:
        return self.status is PlanStatus.SUCCESS

    @property
    def valid_trajectories(self) -> list[Trajectory]:
        return [t for t in self.trajectories if t.valid]


class Health(_Record):
    status: str  # "ok" | "degraded"
    device: str
    models: list[str]
    version: str
    ready: bool = True
    errors: list[str] = []

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class RobotInfo(_Record):
    """One robot of GET /robots: its axes (`joint_names`, in the order of start, goal and q),
    `position_bounds` and `default_limits` ({"lower", "upper"}; {"velocity", "acceleration",
    "jerk"}, per axis), `units`, the obstacles' `workspace_dimension`, whether it takes a
    `goal_pose`, its `collision` model in brief, and the loaded `models` for it."""

    name: str
    dof: int
    joint_names: tuple[str, ...]
    units: dict[str, str] = {}
    position_bounds: dict[str, list[float]]
    default_limits: dict[str, list[float]]
    workspace_dimension: int
    goal_pose: bool = False
    collision: dict[str, Any] = {}
    models: list[str] = []
    default_model: str | None = None


class SceneInfo(_Record):
    """One shipped scene of GET /scenes: its `obstacles` (wire dicts, added by `scene=`), the
    benchmark's unseen `extra_obstacles` (not added), the `robots` that plan in it and the
    loaded `models` trained in it."""

    name: str
    dimension: int
    workspace: dict[str, list[float]]
    obstacles: list[dict[str, Any]]
    extra_obstacles: list[dict[str, Any]] = []
    robots: list[str] = []
    models: list[str] = []


class ModelCard(BaseModel):
    """A checkpoint's card from GET /models; keys beyond these stay available as attributes."""

    model_config = ConfigDict(frozen=True, extra="allow")

    id: str
    robot: str
    scene: str | None = None
    sha256: str
    recommended: dict[str, Any] = {}
