"""Typed records handed between the planner's stages and to the service: the plan request,
its options, and the result. No HTTP here; the service maps its wire schemas onto these."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import torch

from .scenes import Obstacle
from .verify import Rejection, VerificationReport


class PlanStatus(str, Enum):
    SUCCESS = "SUCCESS"
    NO_VALID_TRAJECTORY = "NO_VALID_TRAJECTORY"
    START_IN_COLLISION = "START_IN_COLLISION"
    GOAL_IN_COLLISION = "GOAL_IN_COLLISION"
    START_OUT_OF_LIMITS = "START_OUT_OF_LIMITS"
    GOAL_OUT_OF_LIMITS = "GOAL_OUT_OF_LIMITS"
    TIMED_OUT = "TIMED_OUT"
    NO_IK_SOLUTION = "NO_IK_SOLUTION"  # a pose goal that no collision-free configuration reaches


class Solver(str, Enum):
    RK4 = "rk4"
    MIDPOINT = "midpoint"
    EULER = "euler"


class ReturnMode(str, Enum):
    VALID = "valid"
    ALL = "all"
    BEST = "best"


class FallbackMode(str, Enum):
    """auto: the fallback stage runs when the field gives fewer than min_valid valid
    trajectories and the deadline allows; never: the field alone."""

    AUTO = "auto"
    NEVER = "never"


class Source(str, Enum):
    """Which stage produced a trajectory."""

    FIELD = "field"
    FALLBACK = "fallback"


@dataclass(frozen=True)
class Guidance:
    """Guidance weights; None means the model card's default."""

    collision: float | None = None
    smoothness: float | None = None
    prior: float | None = None
    start_fraction: float | None = None


@dataclass(frozen=True, kw_only=True)
class GuidanceWeights:
    """Resolved guidance weights (ARCHITECTURE.md §4); collision is a speed in normalised units per
    unit of flow time. collision has no default: a request's comes from the model card's
    recommendation (models.card.Recommendation.guidance), the one source of sampling
    defaults. Guidance acts for flow time t >= start_fraction (ARCHITECTURE.md §4: 0.25); the other
    terms are off (or neutral) unless a card or a request sets them."""

    collision: float
    start_fraction: float = 0.25
    smoothness: float = 0.0
    consistency: float = 0.0
    prior: float = 1.0
    clip: float = 1.0
    margin: float = 0.03


@dataclass(frozen=True)
class Limits:
    """Scaling factors in (0, 1] on the robot's limits, or explicit per-axis limits."""

    velocity_scale: float = 1.0
    acceleration_scale: float = 1.0
    jerk_scale: float = 1.0
    max_velocity: tuple[float, ...] | None = None
    max_acceleration: tuple[float, ...] | None = None
    max_jerk: tuple[float, ...] | None = None


@dataclass(frozen=True)
class RankingWeights:
    """Cost of a valid trajectory, lower ranks first (ARCHITECTURE.md §5):
    duration * T [s] + length * D [path length] + jerk * normalised jerk (dimensionless,
    models.metrics.normalised_jerk; ~19 for a minimum-jerk straight line). Robots are judged
    by cycle time, so duration leads; the jerk term breaks ties towards smooth motion."""

    duration: float = 1.0
    length: float = 0.0
    jerk: float = 0.02


@dataclass(frozen=True)
class GoalPose:
    """A goal for the Panda's hand (`panda_hand`) instead of a configuration: position (3,) in the
    base frame, orientation [x, y, z, w] (ROS order), reached within the tolerances (m, rad)."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    position_tolerance: float = 1e-3
    orientation_tolerance: float = 1e-2


@dataclass(frozen=True)
class PlanRequest:
    """`goal` (a configuration) or `goal_pose` (the Panda's hand pose): exactly one of them."""

    robot: str
    start: tuple[float, ...]
    goal: tuple[float, ...] | None = None
    scene: str | None = None
    model: str | None = None
    obstacles: tuple[Obstacle, ...] = ()
    num_trajectories: int = 25
    length: int = 64
    dt: float | None = None  # seconds: evaluate at this fixed rate instead of at `length` points
    steps: int | None = None
    solver: Solver | None = None
    guidance: Guidance = field(default_factory=Guidance)
    limits: Limits = field(default_factory=Limits)
    polish_iterations: int | None = None
    duration: float | None = None
    seed: int | None = None
    return_mode: ReturnMode = ReturnMode.VALID
    timeout_s: float | None = None
    min_valid: int = 1
    fallback: FallbackMode = FallbackMode.AUTO
    ranking: RankingWeights = field(default_factory=RankingWeights)
    goal_pose: GoalPose | None = None


@dataclass(frozen=True)
class Channels:
    """Sampled channels in physical phase units: Q, Q', Q'' each (N, H, d). What every
    sampling stage (the field, the baselines) hands to the finish (fit -> polish -> time ->
    verify -> rank)."""

    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor


@dataclass(frozen=True)
class Spline:
    """A timed trajectory as the curve it was sampled from: q(t) = S(t / duration) on
    [0, duration], S the clamped B-spline of `degree` over phase [0, 1] with `knots`
    (n + degree + 1,) and `control` points (n, d); velocity, acceleration and jerk are the
    phase derivatives divided by duration, duration^2, duration^3 (uniform time scaling)."""

    degree: int
    knots: np.ndarray
    control: np.ndarray


@dataclass(frozen=True)
class TrajectoryResult:
    """One timed trajectory and its verification report. t (L,), q/qd/qdd/qddd (L, d) in
    physical units. The verdict's fields read through (valid, rejected_by, ...)."""

    duration: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    cost: float
    verification: VerificationReport
    source: Source = Source.FIELD
    qddd: np.ndarray | None = None  # (L, d) jerk; None where a stage has none to give
    spline: Spline | None = None  # the curve q, qd, qdd, qddd were sampled from

    @property
    def valid(self) -> bool:
        return self.verification.valid

    @property
    def rejected_by(self) -> tuple[Rejection, ...]:
        return self.verification.rejected_by

    @property
    def collision_free(self) -> bool:
        return self.verification.collision_free

    @property
    def min_clearance(self) -> float:
        return self.verification.min_clearance

    @property
    def within_limits(self) -> bool:
        return self.verification.within_limits

    @property
    def limit_ratio(self) -> float:
        return self.verification.limit_ratio


@dataclass(frozen=True)
class ModelInfo:
    id: str
    robot: str
    scene: str | None
    sha256: str


@dataclass(frozen=True)
class StageTimings:
    """Milliseconds per stage, the same stages for the planner and every baseline.
    sampling: the sampler alone (the field's integration, a baseline's `sample`); polish: fit,
    polish and sanitise; smoothing: the jerk-minimising pass after the polish; verification:
    timing, Coal, Ruckig and ranking, of which `timing` (retiming along the path and the time
    scaling), `collision` (Coal) and `limits` (Ruckig); fallback: the whole fallback stage
    (RRT-Connect, its field redraws and their finish; 0 when it did not run); ik: the inverse
    kinematics of a pose goal (0 for a configuration goal); total: the wall time of the whole
    request (at least the sum: it also holds checks and set-up)."""

    sampling: float = 0.0
    polish: float = 0.0
    verification: float = 0.0
    fallback: float = 0.0
    total: float = 0.0
    smoothing: float = 0.0
    timing: float = 0.0
    collision: float = 0.0
    limits: float = 0.0
    ik: float = 0.0


@dataclass(frozen=True)
class PlanResult:
    status: PlanStatus
    best: int | None
    trajectories: tuple[TrajectoryResult, ...]
    num_sampled: int
    num_valid: int
    model: ModelInfo
    timing_ms: StageTimings
