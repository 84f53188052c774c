"""The wire form of one returned trajectory (ARCHITECTURE.md §7): its waypoints, its verdict and
the spline they were sampled from, mapped from the core's TrajectoryResult."""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from flowmp.models.requests import TrajectoryResult


class _Out(BaseModel):
    model_config = ConfigDict(frozen=True)


RejectionOut = Literal["collision", "limits", "workspace", "endpoints"]  # models.verify.Rejection, in its order


class SplineOut(_Out):
    """The curve the waypoints were sampled from: q(t) = S(t / duration), S the clamped B-spline of
    `degree` over phase [0, 1]; velocity, acceleration and jerk are its 1st to 3rd derivatives over duration^k."""

    degree: int
    knots: list[float] = Field(description="[n + degree + 1] on [0, 1]")
    control_points: list[list[float]] = Field(description="[n][d]")


class TrajectoryOut(_Out):
    duration: float
    joint_names: list[str] = Field(description="[d] the robot's names of its axes, in the order of q's columns")
    t: list[float] = Field(description="[L] seconds, 0 .. duration")
    q: list[list[float]] = Field(description="[L][d] positions")
    qd: list[list[float]] = Field(description="[L][d] velocities")
    qdd: list[list[float]] = Field(description="[L][d] accelerations")
    qddd: list[list[float]] | None = Field(None, description="[L][d] jerks (the timed spline's third derivative)")
    collision_free: bool
    min_clearance: float | None = Field(description="m; null when the request has no obstacles (+inf)")
    within_limits: bool = Field(description="velocity / acceleration / jerk within limits and every waypoint "
                                            "inside the position bounds. For collision-free "
                                            "trajectories: the continuous trajectory proven within the limits by "
                                            "the timing's spline bounds (the one ranked first also passes Ruckig "
                                            "on every segment), otherwise every segment checked by Ruckig; "
                                            "waypoint states only for trajectories already in collision")
    limit_ratio: float | None = Field(description="worst used fraction of a limit; null where Ruckig failed (+inf)")
    cost: float | None
    valid: bool
    rejected_by: list[RejectionOut] = Field(
        description="why the trajectory is not valid, in this order: 'collision' (Coal found a collision), "
                    "'limits' (a velocity / acceleration / jerk limit), 'workspace' (a waypoint outside the "
                    "robot's position bounds), 'endpoints' (the ends are not start / goal); empty when valid. "
                    "On a trajectory rejected for another reason, 'limits' comes from its waypoint states only")
    source: Literal["field", "fallback"] = Field(
        description="the stage that produced it: the motion field, or the fallback planner's path (possibly "
                    "redrawn by the field)")
    spline: SplineOut | None = Field(None, description="the exact curve, to evaluate between waypoints")


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _rows(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


def _array(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def trajectory_payload(t: TrajectoryResult, joint_names: list[str]) -> dict:
    """`trajectory_out`'s fields as a dict whose arrays stay numpy (service.schemas.plan_payload
    writes them with orjson, non-finite entries as null, as pydantic's serialiser does). Keep it
    in step with TrajectoryOut: tests/test_wire.py holds the two JSONs equal byte for byte."""
    s = t.spline
    return {
        "duration": float(t.duration), "joint_names": joint_names, "t": _array(t.t), "q": _array(t.q),
        "qd": _array(t.qd), "qdd": _array(t.qdd), "qddd": None if t.qddd is None else _array(t.qddd),
        "collision_free": bool(t.collision_free), "min_clearance": _finite_or_none(t.min_clearance),
        "within_limits": bool(t.within_limits), "limit_ratio": _finite_or_none(t.limit_ratio),
        "cost": _finite_or_none(t.cost), "valid": bool(t.valid), "rejected_by": [r.value for r in t.rejected_by],
        "source": t.source.value,
        "spline": None if s is None else {"degree": int(s.degree), "knots": _array(s.knots),
                                          "control_points": _array(s.control)},
    }


def _spline(t: TrajectoryResult) -> SplineOut | None:
    s = t.spline
    return None if s is None else SplineOut.model_construct(degree=s.degree, knots=_rows(s.knots),
                                                            control_points=_rows(s.control))


def trajectory_out(t: TrajectoryResult, joint_names: list[str]) -> TrajectoryOut:
    # Built unvalidated: the core already guarantees the types, and a 256 x 1024 batch would
    # spend most of its serialisation time re-validating floats. Non-finite array entries
    # (only in invalid trajectories) are written as null by pydantic's serialiser.
    return TrajectoryOut.model_construct(
        duration=float(t.duration), joint_names=joint_names, t=_rows(t.t), q=_rows(t.q), qd=_rows(t.qd),
        qdd=_rows(t.qdd), spline=_spline(t),
        qddd=None if t.qddd is None else _rows(t.qddd), collision_free=bool(t.collision_free),
        min_clearance=_finite_or_none(t.min_clearance),
        within_limits=bool(t.within_limits), limit_ratio=_finite_or_none(t.limit_ratio),
        cost=_finite_or_none(t.cost), valid=bool(t.valid), rejected_by=[r.value for r in t.rejected_by],
        source=t.source.value)
