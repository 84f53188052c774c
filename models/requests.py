"""Typed records handed between the planner's stages and to the service: the plan request,
its options, and the result. No HTTP here; the service maps its wire schemas onto these."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import torch

from .scenes import Obstacle


class PlanStatus(str, Enum):
    SUCCESS = "SUCCESS"
    NO_VALID_TRAJECTORY = "NO_VALID_TRAJECTORY"
    START_IN_COLLISION = "START_IN_COLLISION"
    GOAL_IN_COLLISION = "GOAL_IN_COLLISION"
    START_OUT_OF_LIMITS = "START_OUT_OF_LIMITS"
    GOAL_OUT_OF_LIMITS = "GOAL_OUT_OF_LIMITS"
    TIMED_OUT = "TIMED_OUT"


class Solver(str, Enum):
    RK4 = "rk4"
    MIDPOINT = "midpoint"
    EULER = "euler"


class ReturnMode(str, Enum):
    VALID = "valid"
    ALL = "all"
    BEST = "best"


@dataclass(frozen=True)
class Guidance:
    """Guidance weights; None means the model card's default."""

    collision: float | None = None
    smoothness: float | None = None
    prior: float | None = None
    start_fraction: float | None = None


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
class PlanRequest:
    robot: str
    start: tuple[float, ...]
    goal: tuple[float, ...]
    scene: str | None = None
    model: str | None = None
    obstacles: tuple[Obstacle, ...] = ()
    num_trajectories: int = 25
    length: int = 64
    steps: int | None = None
    solver: Solver | None = None
    guidance: Guidance = field(default_factory=Guidance)
    limits: Limits = field(default_factory=Limits)
    polish_iterations: int | None = None
    duration: float | None = None
    seed: int | None = None
    return_mode: ReturnMode = ReturnMode.VALID
    timeout_s: float | None = None


@dataclass(frozen=True)
class Channels:
    """Sampled channels in physical phase units: Q, Q', Q'' each (N, H, d). What every
    sampling stage (the field, the baselines) hands to the finish (fit -> polish -> time ->
    verify -> rank)."""

    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor


@dataclass(frozen=True)
class TrajectoryResult:
    """One timed trajectory. t (L,), q/qd/qdd (L, d) in physical units."""

    duration: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    collision_free: bool
    min_clearance: float
    within_limits: bool
    limit_ratio: float
    cost: float
    valid: bool


@dataclass(frozen=True)
class ModelInfo:
    id: str
    robot: str
    scene: str | None
    sha256: str


@dataclass(frozen=True)
class PlanResult:
    status: PlanStatus
    best: int | None
    trajectories: tuple[TrajectoryResult, ...]
    num_sampled: int
    num_valid: int
    model: ModelInfo
    timing_ms: dict[str, float]
