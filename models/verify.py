"""Verification of timed trajectories (DESIGN 2.5, steps 3-5): Coal collision checking,
Ruckig limit checking, endpoint checks, and one report per trajectory.

The collision verdict is Coal's. The analytic torch signed distance
(`models.scenes.signed_distance`) is only a prefilter: dense points whose analytic clearance
exceeds `prefilter_margin` are free; the rest go to Coal one by one.

The limit verdict: waypoint states must be within the velocity / acceleration limits, and
every segment k -> k+1 must be reachable by Ruckig's time-optimal jerk-limited motion within
the trajectory's time step dt. Trajectories the timing proved within the limits at every
instant (planner.Timed.certified) skip the per-segment Ruckig step, as points far from every
obstacle skip Coal: the trajectory between two waypoints is itself such a motion.

Coal notes (coal 3.0 on this machine):
- `CollisionObject.setTranslation` / `setTransform` do NOT refresh the object's AABB; the
  broadphase manager reads the stale AABB (and silently misses collisions) unless
  `computeAABB()` is called after every move.
- `CollisionCallBackDefault.init()` clears its result and `done` flag; call it before every
  `manager.collide`.
- `coal.distance` is signed for sphere/sphere and sphere/box: negative penetration depth,
  exact for both (a test holds it to the torch distance).

Ruckig notes (ruckig 0.19 Python bindings on this machine):
- A successful offline `calculate(input, trajectory)` returns `Result.Working`.
- Invalid input (a NaN, a target state outside the limits, ...) raises `ruckig.RuckigError`
  instead of returning `Result.ErrorInvalidInput`; `_ruckig_duration` handles both.
- Position limits are ignored (not set); intermediate waypoints are never used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Sequence

import coal
import numpy as np
import ruckig
import torch

from .robots import Robot
from .scenes import Box, Obstacle, ObstacleTensors, Sphere, signed_distance

__all__ = [
    "Verdict", "CollisionReport", "LimitReport", "VerificationReport", "CollisionChecker",
    "check_limits", "verify_endpoints", "positions_within_limits", "combine",
]

LIMIT_TOLERANCE = 1e-9      # relative, on waypoint velocity / acceleration
DURATION_TOLERANCE = 1e-9   # absolute (s), on Ruckig's duration vs dt
# Analytic clearance above which a point is free without Coal. The float64 signed distance
# agrees with coal.distance to ~1e-9 (tests/test_verify.py), so 1 mm leaves six orders of
# headroom; at 2 cm every polished point (the polish keeps a 2 cm margin) went to Coal one by
# one, which cost more than the whole rest of the verification at L = 256.
PREFILTER_MARGIN = 1e-3
_SDF_CHUNK = 1 << 16        # points per torch signed-distance call (bounds memory)
# Longer paths get their waypoint clearance coarse-to-fine (CollisionChecker._waypoint_clearance):
# the check then costs about the same at L = 256 as at L = 64.
COARSE_SEGMENTS = 63
_RuckigError = ruckig.RuckigError
_WORKING = ruckig.Result.Working


class Verdict(str, Enum):
    OK = "ok"
    COLLISION = "collision"
    POSITION_LIMIT = "position_limit"
    VELOCITY_LIMIT = "velocity_limit"
    ACCELERATION_LIMIT = "acceleration_limit"
    JERK_LIMIT = "jerk_limit"
    ENDPOINT = "endpoint"


@dataclass(frozen=True)
class CollisionReport:
    """Batched collision result, arrays of shape (N,).

    collision_free:  Coal found no collision at any checked point.
    min_clearance:   min over all checked points of analytic sdf(point) - collision_radius
                     (+inf without obstacles). Negative means penetration.
    first_collision: first segment k (waypoint k -> k+1) containing a colliding point, -1 if
                     free. Waypoint 0 counts to segment 0, waypoint k >= 1 to segment k - 1
                     (the segment that ends there).
    """

    collision_free: np.ndarray
    min_clearance: np.ndarray
    first_collision: np.ndarray


@dataclass(frozen=True)
class LimitReport:
    """Batched limit result, arrays of shape (N,) plus one verdict per trajectory.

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
    limits at waypoint w fails segment max(w - 1, 0).
    verdict: OK, POSITION_LIMIT (only when bounds were passed), VELOCITY_LIMIT or
    ACCELERATION_LIMIT (a waypoint state, or a segment whose mean velocity / mean
    acceleration already exceeds the limit), JERK_LIMIT (Ruckig finds no jerk-limited motion
    within dt).
    """

    within_limits: np.ndarray
    limit_ratio: np.ndarray
    failing_segment: np.ndarray
    verdict: tuple[Verdict, ...]


@dataclass(frozen=True)
class VerificationReport:
    """Verdict for one trajectory. Failure precedence: ENDPOINT, POSITION_LIMIT, COLLISION,
    then the dynamic limit that failed."""

    verdict: Verdict
    collision_free: bool
    min_clearance: float
    within_limits: bool
    limit_ratio: float
    failing_segment: int | None
    first_collision: int | None
    endpoints_ok: bool

    @property
    def valid(self) -> bool:
        return self.verdict is Verdict.OK


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _batched(q) -> np.ndarray:
    q = _as_numpy(q)
    if q.ndim == 2:
        q = q[None]
    if q.ndim != 3:
        raise ValueError(f"expected positions of shape (N, L, d), got {q.shape}")
    return q


# ---------------------------------------------------------------------------------------
# Collision
# ---------------------------------------------------------------------------------------

def _coal_transform(center3: np.ndarray):
    tf = coal.Transform3s()
    tf.setTranslation(np.asarray(center3, dtype=np.float64))
    return tf


def _embed3(points: np.ndarray) -> np.ndarray:
    """(M, 2 or 3) -> (M, 3), z = 0 for 2-D."""
    if points.shape[-1] == 3:
        return np.ascontiguousarray(points, dtype=np.float64)
    out = np.zeros(points.shape[:-1] + (3,), dtype=np.float64)
    out[..., : points.shape[-1]] = points
    return out


def coal_geometry(obstacle: Obstacle, dim: int):
    """Coal geometry and its centre in 3-D for a 2-D or 3-D obstacle.

    2-D boxes get a z edge of max(1, largest edge), so that a point at z = 0 is never nearer
    the z faces than the x / y faces: the z = 0 slice of the 3-D box, and its signed distance,
    is exactly the 2-D box.
    """
    center = _embed3(np.asarray(obstacle.center, dtype=np.float64)[None])[0]
    if isinstance(obstacle, Sphere):
        return coal.Sphere(float(obstacle.radius)), center
    if isinstance(obstacle, Box):
        size = [float(s) for s in obstacle.size]
        if dim == 2:
            size = size + [max(1.0, max(size))]
        return coal.Box(*size), center
    raise TypeError(f"unsupported obstacle {obstacle!r}")


class CollisionChecker:
    """Built once per (robot, obstacle set): Coal collision objects for every obstacle in a
    broadphase manager (coal.DynamicAABBTreeCollisionManager) plus the robot's collision
    sphere. Holds Coal request/result buffers: not thread-safe, one per worker/request.

    Point robots only (point_mass_2d / point_mass_3d); 2-D scenes are embedded in 3-D at z = 0.
    """

    def __init__(self, robot: Robot, obstacles: Sequence[Obstacle], prefilter_margin: float = PREFILTER_MARGIN):
        if robot.dof not in (2, 3) or not robot.is_point:
            raise NotImplementedError(f"CollisionChecker handles 2-D / 3-D point robots, not {robot.name!r}")
        self.robot = robot
        self.dim = robot.dof
        self.radius = float(robot.collision_radius)
        self.check_step = float(robot.check_step)
        self.prefilter_margin = float(prefilter_margin)
        self.obstacles = tuple(obstacles)
        for o in self.obstacles:
            if len(o.center) != self.dim:
                raise ValueError(f"obstacle {o!r} is not {self.dim}-D")
        self._tensors = ObstacleTensors.from_obstacles(self.obstacles, self.dim, dtype=torch.float64)
        self._objects = []
        self._manager = coal.DynamicAABBTreeCollisionManager()
        for o in self.obstacles:
            geom, center = coal_geometry(o, self.dim)
            obj = coal.CollisionObject(geom, _coal_transform(center))
            self._objects.append((geom, obj))  # keep geometries alive
            self._manager.registerObject(obj)
        self._manager.setup()
        self._robot_geom = coal.Sphere(self.radius)
        self._robot_obj = coal.CollisionObject(self._robot_geom, _coal_transform(np.zeros(3)))
        self._callback = coal.CollisionCallBackDefault()

    # -- exact verdict ----------------------------------------------------------------------
    def _coal_hit(self, p3: np.ndarray) -> bool:
        obj = self._robot_obj
        obj.setTranslation(p3)
        obj.computeAABB()  # setTranslation does not refresh the AABB the broadphase uses
        cb = self._callback
        cb.init()
        self._manager.collide(obj, cb)
        return bool(cb.data.result.isCollision())

    def points_in_collision(self, points: np.ndarray) -> np.ndarray:
        """(M, d) -> (M,) bool: Coal's verdict for the robot's sphere at each point (no prefilter)."""
        pts = _as_numpy(points).reshape(-1, self.dim)
        out = np.zeros(len(pts), dtype=bool)
        if not self.obstacles:
            return out
        for i, p in enumerate(_embed3(pts)):
            out[i] = self._coal_hit(p)
        return out

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Analytic sdf(point) - collision_radius for (..., d) points (float64)."""
        pts = _as_numpy(points)
        flat = pts.reshape(-1, self.dim)
        out = np.empty(len(flat))
        for s in range(0, len(flat), _SDF_CHUNK):
            out[s:s + _SDF_CHUNK] = signed_distance(torch.from_numpy(flat[s:s + _SDF_CHUNK]), self._tensors).numpy()
        return (out - self.radius).reshape(pts.shape[:-1])

    # -- dense path check --------------------------------------------------------------------
    def dense_points(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Waypoints and sub-steps of (N, L, d) paths, in path order.

        Returns points (P, d), trajectory index (P,) and segment index (P,). Segment k gets
        ceil(|q[k+1] - q[k]| / check_step) (at least 1) evenly spaced points starting at
        waypoint k; the last segment also gets the last waypoint.
        """
        q = _batched(q)
        n, length, d = q.shape
        if length == 1:
            return q[:, 0].copy(), np.arange(n), np.zeros(n, dtype=np.int64)
        start = q[:, :-1].reshape(-1, d)
        delta = (q[:, 1:] - q[:, :-1]).reshape(-1, d)
        seg_len = np.linalg.norm(delta, axis=-1)
        with np.errstate(invalid="ignore"):
            steps = np.maximum(1, np.ceil(np.nan_to_num(seg_len, nan=0.0, posinf=0.0) / self.check_step)).astype(np.int64)
        count = steps.copy()
        count.reshape(n, length - 1)[:, -1] += 1  # last waypoint of each trajectory
        flat_seg = np.repeat(np.arange(n * (length - 1)), count)
        offsets = np.cumsum(count) - count
        j = np.arange(len(flat_seg)) - np.repeat(offsets, count)
        frac = j / steps[flat_seg]
        points = start[flat_seg] + frac[:, None] * delta[flat_seg]
        traj = flat_seg // (length - 1)
        seg = flat_seg % (length - 1)
        # waypoint k >= 1 (fraction 0) belongs to the segment that ends there
        seg = np.where((j == 0) & (seg > 0), seg - 1, seg)
        return points, traj, seg

    def _waypoint_clearance(self, q: np.ndarray) -> np.ndarray:
        """Clearance (N, L) at every waypoint, or +inf where a waypoint provably cannot matter.

        Up to COARSE_SEGMENTS segments every waypoint is evaluated. Beyond, only every
        stride-th one is at first: the sdf is 1-Lipschitz, so every point of the polyline
        between two of them (arc length S) has clearance >= (c_a + c_b - S) / 2. Where that
        bound exceeds the prefilter margin and the smallest evaluated clearance, no point in
        between can go to Coal or set min_clearance, and those waypoints stay +inf (check()
        then skips their segments too). The rest are evaluated: the cost follows the path's
        length near obstacles, not L."""
        n, length, d = q.shape
        stride = math.ceil((length - 1) / COARSE_SEGMENTS) if length > 1 else 1
        if stride <= 1:
            return np.nan_to_num(self.clearance(q), nan=-np.inf)
        coarse = np.unique(np.append(np.arange(0, length, stride), length - 1))
        c_coarse = np.nan_to_num(self.clearance(q[:, coarse]), nan=-np.inf)             # (N, C)
        seg_len = np.linalg.norm(q[:, 1:] - q[:, :-1], axis=-1)
        arc = np.concatenate([np.zeros((n, 1)), np.cumsum(seg_len, axis=1)], axis=1)[:, coarse]
        bound = 0.5 * (c_coarse[:, :-1] + c_coarse[:, 1:] - np.diff(arc, axis=1))     # (N, C - 1)
        need = ~(bound > self.prefilter_margin) | ~(bound >= c_coarse.min(axis=1, keepdims=True))
        c_wp = np.full((n, length), np.inf)
        c_wp[:, coarse] = c_coarse
        t_idx, j_idx = np.nonzero(need)
        if len(t_idx):
            first, last = coarse[j_idx] + 1, coarse[j_idx + 1]                             # interior waypoints
            count = last - first
            rep = np.repeat(np.arange(len(t_idx)), count)
            k_idx = np.repeat(first, count) + np.arange(len(rep)) - np.repeat(np.cumsum(count) - count, count)
            tt = t_idx[rep]
            c_wp[tt, k_idx] = np.nan_to_num(self.clearance(q[tt, k_idx]), nan=-np.inf)
        return c_wp

    def check(self, q: np.ndarray) -> CollisionReport:
        """Collision report for (N, L, d) position paths (linear between waypoints).

        The checked points are `dense_points(q)`: every waypoint plus sub-steps, so that no
        point moves more than robot.check_step between two checks. Coal decides; the analytic
        clearance (sdf - radius) only filters:
        1. clearance c at every waypoint (exact);
        2. the sdf is 1-Lipschitz, so every point of segment k (length l) has clearance
           >= (c_k + c_k+1 - l) / 2. Sub-steps are evaluated only on segments where that bound
           is <= prefilter_margin or below the trajectory's smallest waypoint clearance
           (so min_clearance is the exact minimum over all checked points);
        3. checked points with clearance <= prefilter_margin go to Coal in path order, and a
           trajectory stops at its first Coal collision.
        """
        q = _batched(q)
        n, length, d = q.shape
        first = np.full(n, -1, dtype=np.int64)
        if not self.obstacles:
            return CollisionReport(np.ones(n, dtype=bool), np.full(n, np.inf), first)
        margin = self.prefilter_margin
        c_wp = self._waypoint_clearance(q)                                         # (N, L)
        min_clearance = c_wp.min(axis=1)
        # candidate waypoints: (traj, key along the path, segment, point)
        wp_t, wp_k = np.nonzero(~(c_wp > margin))
        parts_traj, parts_key, parts_seg, parts_pts = [wp_t], [wp_k.astype(np.float64)], [np.maximum(wp_k - 1, 0)], [q[wp_t, wp_k]]
        if length > 1:
            delta = q[:, 1:] - q[:, :-1]
            seg_len = np.nan_to_num(np.linalg.norm(delta, axis=-1), nan=np.inf)      # (N, L-1)
            bound = 0.5 * (c_wp[:, :-1] + c_wp[:, 1:] - seg_len)
            with np.errstate(invalid="ignore"):
                steps = np.ceil(seg_len / self.check_step)
            need = (~(bound > margin) | (bound < min_clearance[:, None])) & (steps > 1)
            st, sk = np.nonzero(need)
            if len(st):
                steps_sel = steps[st, sk]
                if not np.all(np.isfinite(steps_sel)):
                    # non-finite path: reported in collision at that segment, no sub-steps
                    bad = ~np.isfinite(steps_sel)
                    np.minimum.at(min_clearance, st[bad], -np.inf)
                    parts_traj.append(st[bad]); parts_key.append(sk[bad] + 0.5); parts_seg.append(sk[bad])
                    parts_pts.append(np.full((int(bad.sum()), d), np.nan))
                    st, sk, steps_sel = st[~bad], sk[~bad], steps_sel[~bad]
                count = steps_sel.astype(np.int64) - 1                                 # interior sub-steps
                rep = np.repeat(np.arange(len(st)), count)
                offsets = np.cumsum(count) - count
                j = np.arange(len(rep)) - np.repeat(offsets, count) + 1
                frac = j / steps_sel[rep]
                t_idx, k_idx = st[rep], sk[rep]
                pts = q[t_idx, k_idx] + frac[:, None] * delta[t_idx, k_idx]
                c_sub = np.nan_to_num(self.clearance(pts), nan=-np.inf)
                np.minimum.at(min_clearance, t_idx, c_sub)
                keep = ~(c_sub > margin)
                parts_traj.append(t_idx[keep]); parts_key.append(k_idx[keep] + frac[keep])
                parts_seg.append(k_idx[keep]); parts_pts.append(pts[keep])
        cand_traj = np.concatenate(parts_traj)
        if len(cand_traj):
            cand_key = np.concatenate(parts_key)
            order = np.lexsort((cand_key, cand_traj))
            cand_traj = cand_traj[order]
            cand_seg = np.concatenate(parts_seg)[order].tolist()
            p3 = _embed3(np.concatenate(parts_pts)[order])
            finite = np.isfinite(p3).all(axis=1).tolist()
            next_traj = np.searchsorted(cand_traj, cand_traj, side="right").tolist()
            cand_traj = cand_traj.tolist()
            i, total = 0, len(cand_traj)
            while i < total:
                if not finite[i] or self._coal_hit(p3[i]):
                    first[cand_traj[i]] = cand_seg[i]
                    i = next_traj[i]
                else:
                    i += 1
        return CollisionReport(first < 0, min_clearance, first)


# ---------------------------------------------------------------------------------------
# Limits
# ---------------------------------------------------------------------------------------

def positions_within_limits(robot: Robot, q: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(N,) bool: every waypoint of (N, L, d) positions inside [robot.lower, robot.upper]."""
    q = _batched(q)
    ok = (q >= robot.lower - tol) & (q <= robot.upper + tol)
    return ok.all(axis=(1, 2))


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
    arr = np.broadcast_to(_as_numpy(value), (d,)).astype(np.float64)
    if not np.all(arr > 0):
        raise ValueError(f"limits must be positive, got {arr}")
    return arr


def check_limits(q, qd, qdd, dt, max_velocity, max_acceleration, max_jerk, *,
                 lower=None, upper=None, segments_for=None, certified=None) -> LimitReport:
    """Velocity / acceleration / jerk verification of (N, L, d) timed trajectories sampled
    at uniform time step dt (scalar or (N,)).

    1. Waypoint states: |qd| <= v_max and |qdd| <= a_max per axis (relative tolerance 1e-9);
       with `lower` / `upper` also the positions (POSITION_LIMIT).
    2. Segments k -> k+1 in order, up to the first failing one: one Ruckig(d) instance
       computes the time-optimal jerk-limited motion between the two waypoint states with
       `minimum_duration = dt`; the segment passes if its duration is <= dt + 1e-9.
    See LimitReport for what limit_ratio reports.

    `segments_for` (N,) bool restricts step 2 to those trajectories (the planner passes the
    collision-free ones: a trajectory already invalid is not worth 5 us per segment); the
    others get the step-1 verdict and the vectorised ratio only.

    `certified` (N,) bool marks trajectories proven within the limits at every instant
    (planner.Timed.certified). Step 2 is skipped for them, the way the analytic clearance
    prefilters Coal: between waypoints k and k+1 the trajectory itself is a motion within the
    limits lasting exactly dt, so Ruckig (complete for this problem) finds one too. What is
    not certified still goes through Ruckig segment by segment; tests/test_verify.py holds
    the certificate to Ruckig, and the planner still runs Ruckig over every segment of the
    trajectory it ranks first.

    Cost (measured on the 2-core dev CPU, 2-D, 25 x 64 timed quintic splines): 7.5-8.5 ms
    when all 1575 segments pass through Ruckig (~5 us per segment: ~3.8 us Ruckig's
    calculate with a minimum duration, ~0.6 us setting its input, the rest bookkeeping);
    ~3 ms for the same batch sped up 20 % (each trajectory stops at its first failure).
    """
    q, qd, qdd = _batched(q), _batched(qd), _batched(qdd)
    if not (q.shape == qd.shape == qdd.shape):
        raise ValueError(f"q, qd, qdd shapes differ: {q.shape}, {qd.shape}, {qdd.shape}")
    n, length, d = q.shape
    dt = np.broadcast_to(_as_numpy(dt), (n,)).astype(np.float64)
    if not np.all(np.isfinite(dt) & (dt > 0)):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    v_max, a_max, j_max = (_per_axis(x, d) for x in (max_velocity, max_acceleration, max_jerk))
    tol = 1.0 + LIMIT_TOLERANCE

    with np.errstate(invalid="ignore", divide="ignore"):
        r_vel = np.where(np.isfinite(qd), np.abs(qd) / v_max, np.inf).max(axis=2)     # (N, L)
        r_acc = np.where(np.isfinite(qdd), np.abs(qdd) / a_max, np.inf).max(axis=2)
        pos_bad = ~np.isfinite(q).all(axis=2)
        if lower is not None or upper is not None:
            lo = -np.inf if lower is None else _as_numpy(lower)
            hi = np.inf if upper is None else _as_numpy(upper)
            pos_bad |= ((q < lo - 1e-9) | (q > hi + 1e-9)).any(axis=2)
        if length > 1:
            r_jerk_mean = (np.abs(np.diff(qdd, axis=1)) / dt[:, None, None] / j_max).max(axis=2)  # (N, L-1)
            r_jerk_mean = np.where(np.isnan(r_jerk_mean), np.inf, r_jerk_mean)
            mean_vel_bad = (np.abs(np.diff(q, axis=1)) / dt[:, None, None] > v_max * tol).any(axis=2)
            mean_acc_bad = (np.abs(np.diff(qd, axis=1)) / dt[:, None, None] > a_max * tol).any(axis=2)
        else:
            r_jerk_mean = np.zeros((n, 0))
    ratio = np.maximum(r_vel.max(axis=1), r_acc.max(axis=1))
    if length > 1:
        ratio = np.maximum(ratio, r_jerk_mean.max(axis=1))

    wp_bad = pos_bad | (r_vel > tol) | (r_acc > tol)                            # (N, L)
    any_wp_bad = wp_bad.any(axis=1)
    first_wp = np.where(any_wp_bad, wp_bad.argmax(axis=1), -1)
    failing = np.full(n, -1, dtype=np.int64)
    verdicts: list[Verdict] = [Verdict.OK] * n

    # Segments to run through Ruckig per trajectory: those before the first bad waypoint state.
    n_seg = length - 1
    ruckig_upto = np.where(any_wp_bad, np.maximum(first_wp - 1, 0), n_seg)
    if segments_for is not None:
        ruckig_upto = np.where(np.asarray(segments_for, dtype=bool).reshape(n), ruckig_upto, 0)
    if certified is not None:
        ruckig_upto = np.where(_as_numpy(certified).astype(bool).reshape(n) & ~any_wp_bad, 0, ruckig_upto)
    for i in np.flatnonzero(any_wp_bad):
        w = first_wp[i]
        failing[i] = max(w - 1, 0)
        verdicts[i] = (Verdict.POSITION_LIMIT if pos_bad[i, w] else
                       Verdict.VELOCITY_LIMIT if r_vel[i, w] > tol else Verdict.ACCELERATION_LIMIT)

    if n_seg > 0 and ruckig_upto.max() > 0:
        otg = ruckig.Ruckig(d)
        inp = ruckig.InputParameter(d)
        traj = ruckig.Trajectory(d)
        inp.max_velocity = v_max.tolist()
        inp.max_acceleration = a_max.tolist()
        inp.max_jerk = j_max.tolist()
        for i in np.flatnonzero(ruckig_upto > 0).tolist():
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
                seg_ratio = math.inf if duration is None else (duration / step) ** 3
                ratio[i] = max(ratio[i], seg_ratio)
                verdicts[i] = (Verdict.VELOCITY_LIMIT if mean_vel_bad[i, k] else
                               Verdict.ACCELERATION_LIMIT if mean_acc_bad[i, k] else Verdict.JERK_LIMIT)
                break
    within = failing < 0
    return LimitReport(within, ratio, failing, tuple(verdicts))


# ---------------------------------------------------------------------------------------
# Endpoints and the combined report
# ---------------------------------------------------------------------------------------

def verify_endpoints(q, start, goal, tol: float = 1e-6) -> np.ndarray:
    """(N,) bool: waypoint 0 equals start and waypoint L-1 equals goal within tol (max-abs,
    per axis). start / goal: (d,) or (N, d)."""
    q = _batched(q)
    start, goal = _as_numpy(start), _as_numpy(goal)
    ok_start = np.abs(q[:, 0] - start) <= tol
    ok_goal = np.abs(q[:, -1] - goal) <= tol
    return (ok_start & ok_goal).all(axis=-1)


def combine(collision: CollisionReport, limits: LimitReport, endpoints_ok: np.ndarray,
            positions_ok: np.ndarray | None = None) -> list[VerificationReport]:
    """One VerificationReport per trajectory. `positions_ok` (N,) bool, e.g. from
    positions_within_limits, makes out-of-bounds trajectories POSITION_LIMIT failures (and
    not within_limits), as does a POSITION_LIMIT verdict of check_limits(lower=, upper=).
    Precedence: ENDPOINT, POSITION_LIMIT, COLLISION, dynamic limits."""
    endpoints_ok = np.asarray(endpoints_ok, dtype=bool).reshape(-1)
    n = len(endpoints_ok)
    pos_ok = np.ones(n, dtype=bool) if positions_ok is None else np.asarray(positions_ok, dtype=bool).reshape(-1)
    lengths = {len(collision.collision_free), len(limits.within_limits), len(pos_ok), n}
    if len(lengths) != 1:
        raise ValueError(f"report batch sizes differ: {sorted(lengths)}")
    out = []
    for i in range(n):
        free = bool(collision.collision_free[i])
        dyn_ok = bool(limits.within_limits[i])
        position_ok = bool(pos_ok[i]) and limits.verdict[i] is not Verdict.POSITION_LIMIT
        within = dyn_ok and position_ok
        if not endpoints_ok[i]:
            verdict = Verdict.ENDPOINT
        elif not position_ok:
            verdict = Verdict.POSITION_LIMIT
        elif not free:
            verdict = Verdict.COLLISION
        elif not dyn_ok:
            verdict = limits.verdict[i]
        else:
            verdict = Verdict.OK
        fail_seg = int(limits.failing_segment[i])
        first_col = int(collision.first_collision[i])
        out.append(VerificationReport(
            verdict=verdict,
            collision_free=free,
            min_clearance=float(collision.min_clearance[i]),
            within_limits=within,
            limit_ratio=float(limits.limit_ratio[i]),
            failing_segment=None if fail_seg < 0 else fail_seg,
            first_collision=None if first_col < 0 else first_col,
            endpoints_ok=bool(endpoints_ok[i]),
        ))
    return out
