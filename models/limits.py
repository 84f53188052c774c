"""Ruckig limit checking of timed trajectories (ARCHITECTURE.md §5, step 3).

Waypoint states must be within the velocity / acceleration limits, and every segment
k -> k+1 must be reachable by Ruckig's time-optimal jerk-limited motion within the
trajectory's time step dt. Trajectories the timing proved within the limits at every instant
(finish.Timed.certified) skip the per-segment Ruckig step, as points far from every obstacle
skip Coal: the trajectory between two waypoints is itself such a motion.

Every call builds its own Ruckig instance and buffers, so concurrent calls are independent.

Ruckig notes (ruckig 0.19 Python bindings on this machine):
- A successful offline `calculate(input, trajectory)` returns `Result.Working`.
- Invalid input (a NaN, a target state outside the limits, ...) raises `ruckig.RuckigError`
  instead of returning `Result.ErrorInvalidInput`; `_ruckig_duration` handles both.
- Position limits are ignored (not set); intermediate waypoints are never used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import ruckig

from .arrays import as_float64, batched_paths
from .deadline import NO_DEADLINE, Deadline

__all__ = ["LimitReport", "check_limits"]

LIMIT_TOLERANCE = 1e-9      # relative, on waypoint velocity / acceleration
DURATION_TOLERANCE = 1e-9   # absolute (s), on Ruckig's duration vs dt
_RuckigError = ruckig.RuckigError
_WORKING = ruckig.Result.Working


@dataclass(frozen=True)
class LimitReport:
    """Batched limit result, arrays of shape (N,).

    limit_ratio is the worst of
      - |qd| / v_max and |qdd| / a_max over all waypoints and axes,
      - the mean-jerk ratio |qdd[k+1] - qdd[k]| / dt / j_max over all segments and axes
        (a lower bound on the peak jerk any motion between the two states needs),
      - for the first segment Ruckig rejects: (T_ruckig / dt)^3, the factor by which the
        jerk limit would have to grow if that segment's time-optimal motion were squeezed
        into dt by time scaling (exact for rest-to-rest segments); +inf where Ruckig raised
        (invalid input, e.g. a non-finite value) - callers serialising to JSON must map it.
    <= 1 means within limits (up to the 1e-9 tolerances).

    failing_segment: first failing segment k (k -> k+1), -1 if none. A waypoint state out of
    limits (or non-finite) at waypoint w fails segment max(w - 1, 0).
    """

    within_limits: np.ndarray
    limit_ratio: np.ndarray
    failing_segment: np.ndarray


def _ruckig_duration(otg, inp, traj) -> float | None:
    """Ruckig's duration for the prepared input, or None when it fails (exception or a
    result other than Working)."""
    try:
        result = otg.calculate(inp, traj)
    except (_RuckigError, ValueError):  # ValueError: result codes this binding cannot map (e.g. -101)
        return None
    if result != _WORKING:
        return None
    return float(traj.duration)


def _per_axis(value, d: int) -> np.ndarray:
    arr = np.broadcast_to(as_float64(value), (d,)).astype(np.float64)
    if not np.all(arr > 0):
        raise ValueError(f"limits must be positive, got {arr}")
    return arr


def check_limits(q, qd, qdd, dt, max_velocity, max_acceleration, max_jerk, *,
                 segments_for=None, certified=None, deadline: Deadline = NO_DEADLINE) -> LimitReport:
    """Velocity / acceleration / jerk verification of (N, L, d) timed trajectories sampled
    at uniform time step dt (scalar or (N,)).

    1. Waypoint states: |qd| <= v_max and |qdd| <= a_max per axis (relative tolerance 1e-9),
       positions finite.
    2. Segments k -> k+1 in order, up to the first failing one: one Ruckig(d) instance
       computes the time-optimal jerk-limited motion between the two waypoint states with
       `minimum_duration = dt`; the segment passes if its duration is <= dt + 1e-9.
    See LimitReport for what limit_ratio reports. Position bounds are the workspace check
    (models.verify.positions_within_limits), not this one.

    `segments_for` (N,) bool restricts step 2 to those trajectories (the planner passes the
    collision-free ones: a trajectory already invalid is not worth 5 us per segment); the
    others get the step-1 verdict and the vectorised ratio only.

    `certified` (N,) bool marks trajectories proven within the limits at every instant
    (finish.Timed.certified). Step 2 is skipped for them, the way the analytic clearance
    prefilters Coal: between waypoints k and k+1 the trajectory itself is a motion within the
    limits lasting exactly dt, so Ruckig (complete for this problem) finds one too. What is
    not certified still goes through Ruckig segment by segment; tests/test_verify.py holds
    the certificate to Ruckig, and the planner still runs Ruckig over every segment of the
    trajectory it ranks first.

    Cost (measured on the 2-core dev CPU, 2-D, 25 x 64 timed quintic splines): 7.5-8.5 ms
    when all 1575 segments pass through Ruckig (~5 us per segment: ~3.8 us Ruckig's
    calculate with a minimum duration, ~0.6 us setting its input, the rest bookkeeping);
    ~3 ms for the same batch sped up 20 % (each trajectory stops at its first failure).
    The deadline (models.budget) is checked before each trajectory's segments.
    """
    q, qd, qdd = batched_paths(q), batched_paths(qd), batched_paths(qdd)
    if not (q.shape == qd.shape == qdd.shape):
        raise ValueError(f"q, qd, qdd shapes differ: {q.shape}, {qd.shape}, {qdd.shape}")
    n, length, d = q.shape
    dt = np.broadcast_to(as_float64(dt), (n,)).astype(np.float64)
    if not np.all(np.isfinite(dt) & (dt > 0)):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    v_max, a_max, j_max = (_per_axis(x, d) for x in (max_velocity, max_acceleration, max_jerk))
    tol = 1.0 + LIMIT_TOLERANCE

    with np.errstate(invalid="ignore", divide="ignore"):
        r_vel = np.where(np.isfinite(qd), np.abs(qd) / v_max, np.inf).max(axis=2)     # (N, L)
        r_acc = np.where(np.isfinite(qdd), np.abs(qdd) / a_max, np.inf).max(axis=2)
        pos_bad = ~np.isfinite(q).all(axis=2)
        ratio = np.maximum(r_vel.max(axis=1), r_acc.max(axis=1))
        if length > 1:
            r_jerk_mean = (np.abs(np.diff(qdd, axis=1)) / dt[:, None, None] / j_max).max(axis=2)  # (N, L-1)
            ratio = np.maximum(ratio, np.where(np.isnan(r_jerk_mean), np.inf, r_jerk_mean).max(axis=1))

    wp_bad = pos_bad | (r_vel > tol) | (r_acc > tol)                            # (N, L)
    any_wp_bad = wp_bad.any(axis=1)
    first_wp = np.where(any_wp_bad, wp_bad.argmax(axis=1), -1)
    failing = np.where(any_wp_bad, np.maximum(first_wp - 1, 0), -1).astype(np.int64)

    # Segments to run through Ruckig per trajectory: those before the first bad waypoint state.
    n_seg = length - 1
    ruckig_upto = np.where(any_wp_bad, np.maximum(first_wp - 1, 0), n_seg)
    if segments_for is not None:
        ruckig_upto = np.where(np.asarray(segments_for, dtype=bool).reshape(n), ruckig_upto, 0)
    if certified is not None:
        ruckig_upto = np.where(as_float64(certified).astype(bool).reshape(n) & ~any_wp_bad, 0, ruckig_upto)

    if n_seg > 0 and ruckig_upto.max() > 0:
        otg = ruckig.Ruckig(d)
        inp = ruckig.InputParameter(d)
        traj = ruckig.Trajectory(d)
        inp.max_velocity = v_max.tolist()
        inp.max_acceleration = a_max.tolist()
        inp.max_jerk = j_max.tolist()
        for i in np.flatnonzero(ruckig_upto > 0).tolist():
            deadline.check()
            step = float(dt[i])
            limit = step + DURATION_TOLERANCE
            inp.minimum_duration = step
            qi, qdi, qddi = q[i].tolist(), qd[i].tolist(), qdd[i].tolist()
            for k in range(int(ruckig_upto[i])):
                inp.current_position = qi[k]
                inp.current_velocity = qdi[k]
                inp.current_acceleration = qddi[k]
                inp.target_position = qi[k + 1]
                inp.target_velocity = qdi[k + 1]
                inp.target_acceleration = qddi[k + 1]
                duration = _ruckig_duration(otg, inp, traj)
                if duration is not None and duration <= limit:
                    continue
                failing[i] = k
                ratio[i] = max(ratio[i], math.inf if duration is None else (duration / step) ** 3)
                break
    return LimitReport(failing < 0, ratio, failing)
