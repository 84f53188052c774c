"""Coal collision checking of position paths (ARCHITECTURE.md §5, step 4), split the way Pinocchio
splits Model and Data:

- `CollisionChecker` is immutable, built once per (robot, obstacle set): the obstacles' Coal
  geometry in a broadphase manager and the obstacle tensors of the analytic prefilter. One
  checker can be shared by any number of threads.
- `CollisionScratch` holds what a query mutates: the robot's moving collision object and the
  callback with its request / result. Every `check` / `points_in_collision` call makes its
  own (~7 us), so concurrent calls on one checker never touch each other's buffers.

The verdict is Coal's. The analytic torch signed distance (`models.scenes.signed_distance`)
is only a prefilter: dense points whose analytic clearance exceeds `prefilter_margin` are
free; the rest go to Coal one by one.

Coal notes (coal 3.0 on this machine):
- `CollisionObject.setTranslation` / `setTransform` do NOT refresh the object's AABB; the
  broadphase manager reads the stale AABB (and silently misses collisions) unless
  `computeAABB()` is called after every move.
- `CollisionCallBackDefault.init()` clears its result and `done` flag; call it before every
  `manager.collide`.
- `DynamicAABBTreeCollisionManager.collide(object, callback)` is const: it only reads the
  tree and the registered objects (its one mutable member, the tested-pair set, serves
  manager-vs-manager queries), so the manager belongs to the shared part.
- `coal.distance` is signed for sphere/sphere and sphere/box: negative penetration depth,
  exact for both, oriented boxes too (tests hold it to the torch distance). Inside a cylinder
  it reports the radial depth, not the distance to the nearer cap; outside it is exact.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import coal
import numpy as np
import torch

from .arrays import as_float64, batched_paths
from .robots import Robot
from .scenes import Obstacle, ObstacleTensors, signed_distance

__all__ = ["CollisionReport", "CollisionChecker", "CollisionScratch", "coal_geometry", "PREFILTER_MARGIN"]

# Analytic clearance above which a point is free without Coal. The float64 signed distance
# agrees with coal.distance to ~1e-9 (tests/test_verify.py), so 1 mm leaves six orders of
# headroom; at 2 cm every polished point (the polish keeps a 2 cm margin) went to Coal one by
# one, which cost more than the whole rest of the verification at L = 256.
PREFILTER_MARGIN = 1e-3
# Points per torch signed-distance call: each call holds a few (points x obstacles) float64
# arrays, so the chunk shrinks with the obstacle count to keep them near PAIR_BUDGET pairs
# (measured, bench/peak_rss.py: with a fixed 65,536 points against 556 obstacles the largest
# bounded request grew the RSS by 1.03 GB; with the chunk scaled, by 0.49 GB).
_SDF_CHUNK = 1 << 16        # at most
_SDF_CHUNK_MIN = 1 << 10    # at least (per-call overhead)
PAIR_BUDGET = 1 << 22       # points x obstacles per call: 32 MB per float64 array


def sdf_chunk(obstacles: int) -> int:
    """Points per signed-distance call against `obstacles` obstacles (bounds its memory)."""
    return int(min(_SDF_CHUNK, max(_SDF_CHUNK_MIN, PAIR_BUDGET // max(1, obstacles))))
# Longer paths get their waypoint clearance coarse-to-fine (CollisionChecker._waypoint_clearance):
# the check then costs about the same at L = 256 as at L = 64.
COARSE_SEGMENTS = 63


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
    """Coal geometry (the obstacle's own `coal_shape`) and its centre in 3-D for a 2-D or 3-D
    obstacle; its full placement, rotation included, is `obstacle.coal_placement(dim)`."""
    center = _embed3(np.asarray(obstacle.center, dtype=np.float64)[None])[0]
    return obstacle.coal_shape(dim), center


@dataclass(frozen=True, eq=False)
class CollisionChecker:
    """The immutable, shareable part: robot and obstacles, their Coal collision objects in a
    broadphase manager (coal.DynamicAABBTreeCollisionManager, set up once) and the obstacle
    tensors of the analytic prefilter. Nothing here changes after construction; the buffers
    a query moves live in a CollisionScratch per call.

    Point robots only (point_mass_2d / point_mass_3d); 2-D scenes are embedded in 3-D at z = 0.
    """

    robot: Robot
    obstacles: Sequence[Obstacle]
    prefilter_margin: float = PREFILTER_MARGIN
    _tensors: ObstacleTensors = field(init=False, repr=False)
    _coal_objects: tuple = field(init=False, repr=False)   # (geometry, object) pairs, kept alive
    _manager: coal.DynamicAABBTreeCollisionManager = field(init=False, repr=False)

    def __post_init__(self):
        robot = self.robot
        if robot.dof not in (2, 3) or not robot.is_point:
            raise NotImplementedError(f"CollisionChecker handles 2-D / 3-D point robots, not {robot.name!r}")
        obstacles = tuple(self.obstacles)
        for o in obstacles:
            for name, reason in o.dimension_errors(robot.dof):
                raise ValueError(f"obstacle {o!r}: {name} {reason}")
        objects = []
        manager = coal.DynamicAABBTreeCollisionManager()
        for o in obstacles:
            geom = o.coal_shape(robot.dof)
            obj = coal.CollisionObject(geom, o.coal_placement(robot.dof))
            objects.append((geom, obj))
            manager.registerObject(obj)
        manager.setup()
        set_ = object.__setattr__  # frozen: the derived parts are set once, here
        set_(self, "obstacles", obstacles)
        set_(self, "prefilter_margin", float(self.prefilter_margin))
        set_(self, "_tensors", ObstacleTensors.from_obstacles(obstacles, robot.dof, dtype=torch.float64))
        set_(self, "_coal_objects", tuple(objects))
        set_(self, "_manager", manager)

    @property
    def dim(self) -> int:
        return self.robot.dof

    @property
    def radius(self) -> float:
        return float(self.robot.collision_radius)

    @property
    def check_step(self) -> float:
        return float(self.robot.check_step)

    # -- exact verdict ----------------------------------------------------------------------
    def points_in_collision(self, points: np.ndarray) -> np.ndarray:
        """(M, d) -> (M,) bool: Coal's verdict for the robot's sphere at each point (no prefilter)."""
        pts = as_float64(points).reshape(-1, self.dim)
        out = np.zeros(len(pts), dtype=bool)
        if not self.obstacles:
            return out
        scratch = CollisionScratch(self)
        for i, p in enumerate(_embed3(pts)):
            out[i] = scratch.hit(p)
        return out

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Analytic sdf(point) - collision_radius for (..., d) points (float64)."""
        pts = as_float64(points)
        flat = pts.reshape(-1, self.dim)
        out = np.empty(len(flat))
        chunk = sdf_chunk(len(self.obstacles))
        for s in range(0, len(flat), chunk):
            out[s:s + chunk] = signed_distance(torch.from_numpy(flat[s:s + chunk]), self._tensors).numpy()
        return (out - self.radius).reshape(pts.shape[:-1])

    # -- dense path check --------------------------------------------------------------------
    def dense_points(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Waypoints and sub-steps of (N, L, d) paths, in path order: the points `check`
        decides on (the tests hold `check` to Coal on every one of them).

        Returns points (P, d), trajectory index (P,) and segment index (P,). Segment k gets
        ceil(|q[k+1] - q[k]| / check_step) (at least 1) evenly spaced points starting at
        waypoint k; the last segment also gets the last waypoint.
        """
        q = batched_paths(q)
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
        Safe to call from several threads on one checker (each call has its own scratch).
        """
        q = batched_paths(q)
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
            scratch = CollisionScratch(self)
            i, total = 0, len(cand_traj)
            while i < total:
                if not finite[i] or scratch.hit(p3[i]):
                    first[cand_traj[i]] = cand_seg[i]
                    i = next_traj[i]
                else:
                    i += 1
        return CollisionReport(first < 0, min_clearance, first)


class CollisionScratch:
    """The per-call buffers of one CollisionChecker query (Pinocchio's Data to its Model):
    the robot's collision sphere, moved to each checked point, and the broadphase callback
    whose request / result every collide rewrites. One thread at a time; never shared."""

    __slots__ = ("_manager", "_geometry", "_robot", "_callback")

    def __init__(self, checker: CollisionChecker):
        self._manager = checker._manager
        # its own sphere too: constructing a CollisionObject recomputes the geometry's local AABB
        self._geometry = coal.Sphere(checker.radius)
        self._robot = coal.CollisionObject(self._geometry, _coal_transform(np.zeros(3)))
        self._callback = coal.CollisionCallBackDefault()

    def hit(self, p3: np.ndarray) -> bool:
        """Coal's verdict for the robot's sphere centred at the 3-D point p3."""
        obj = self._robot
        obj.setTranslation(p3)
        obj.computeAABB()  # setTranslation does not refresh the AABB the broadphase uses
        cb = self._callback
        cb.init()
        self._manager.collide(obj, cb)
        return bool(cb.data.result.isCollision())
