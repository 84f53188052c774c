"""One verification report per trajectory (ARCHITECTURE.md §5, step 5): the batched Coal collision
report (`models.collision`) and Ruckig limit report (`models.limits`) together with the
workspace (position bounds) and endpoint checks, and the reasons a trajectory is rejected.

Valid = collision free AND within the dynamic limits AND inside the workspace AND endpoints
equal start / goal (1e-6).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from .arrays import as_float64, batched_paths
from .collision import CollisionReport
from .limits import LimitReport
from .robots import Robot

__all__ = ["Rejection", "VerificationReport", "trajectory_reports", "positions_within_limits", "verify_endpoints"]

ENDPOINT_TOLERANCE = 1e-6   # max-abs per axis, on waypoint 0 vs start and waypoint L-1 vs goal


class Rejection(str, Enum):
    """Why a trajectory is not valid; the wire's `rejected_by` lists them in this order."""

    COLLISION = "collision"   # Coal found a collision at a checked point
    LIMITS = "limits"         # a velocity / acceleration / jerk limit (waypoint state or Ruckig)
    WORKSPACE = "workspace"   # a waypoint outside the robot's position bounds
    ENDPOINTS = "endpoints"   # waypoint 0 / L-1 not at start / goal


@dataclass(frozen=True)
class VerificationReport:
    """The verdict on one trajectory and the numbers behind it.

    collision_free, min_clearance, first_collision: from the CollisionReport (first_collision
    None when free); limits_ok, limit_ratio, failing_segment: from the LimitReport
    (failing_segment None when within); workspace_ok: every waypoint inside the position
    bounds; endpoints_ok: the ends are start and goal.
    """

    collision_free: bool
    min_clearance: float
    first_collision: int | None
    limits_ok: bool
    limit_ratio: float
    failing_segment: int | None
    workspace_ok: bool
    endpoints_ok: bool

    @property
    def within_limits(self) -> bool:
        """Dynamic limits and position bounds both kept (the wire's `within_limits`)."""
        return self.limits_ok and self.workspace_ok

    @property
    def rejected_by(self) -> tuple[Rejection, ...]:
        """The failed checks in Rejection order; empty when valid."""
        failed = (not self.collision_free, not self.limits_ok, not self.workspace_ok, not self.endpoints_ok)
        return tuple(reason for reason, bad in zip(Rejection, failed) if bad)

    @property
    def valid(self) -> bool:
        return not self.rejected_by


def trajectory_reports(collision: CollisionReport, limits: LimitReport, workspace_ok, endpoints_ok) -> tuple[VerificationReport, ...]:
    """One VerificationReport per trajectory from the batched reports and the (N,) bool
    workspace / endpoint verdicts."""
    workspace_ok = np.asarray(workspace_ok, dtype=bool).reshape(-1)
    endpoints_ok = np.asarray(endpoints_ok, dtype=bool).reshape(-1)
    sizes = {len(collision.collision_free), len(limits.within_limits), len(workspace_ok), len(endpoints_ok)}
    if len(sizes) != 1:
        raise ValueError(f"report batch sizes differ: {sorted(sizes)}")
    return tuple(
        VerificationReport(collision_free=bool(free), min_clearance=float(clear), first_collision=_segment(hit),
                           limits_ok=bool(lim_ok), limit_ratio=float(ratio), failing_segment=_segment(seg),
                           workspace_ok=bool(ws), endpoints_ok=bool(ends))
        for free, clear, hit, lim_ok, ratio, seg, ws, ends in zip(
            collision.collision_free, collision.min_clearance, collision.first_collision, limits.within_limits,
            limits.limit_ratio, limits.failing_segment, workspace_ok, endpoints_ok))


def _segment(k) -> int | None:
    return None if k < 0 else int(k)  # the batched reports write "none" as -1


def positions_within_limits(robot: Robot, q: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(N,) bool: every waypoint of (N, L, d) positions inside [robot.lower, robot.upper]
    (the workspace check; non-finite positions are outside)."""
    q = batched_paths(q)
    ok = (q >= robot.lower - tol) & (q <= robot.upper + tol)
    return ok.all(axis=(1, 2))


def verify_endpoints(q, start, goal, tol: float = ENDPOINT_TOLERANCE) -> np.ndarray:
    """(N,) bool: waypoint 0 equals start and waypoint L-1 equals goal within tol (max-abs,
    per axis). start / goal: (d,) or (N, d)."""
    q = batched_paths(q)
    start, goal = as_float64(start), as_float64(goal)
    ok_start = np.abs(q[:, 0] - start) <= tol
    ok_goal = np.abs(q[:, -1] - goal) <= tol
    return (ok_start & ok_goal).all(axis=-1)
