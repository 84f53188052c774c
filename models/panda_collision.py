"""Exact collision checking of Panda joint trajectories with Coal through Pinocchio
(ARCHITECTURE.md §6), split like models/collision.py:

- `PandaCollisionChecker` is immutable, built once per set of world objects: one Pinocchio
  GeometryModel holding the arm's collision geometry (its convex meshes as solids, the
  fingers' boxes: `PandaModel.solid_model`) and the world objects on the base, with the
  SRDF-filtered self-collision pairs and every (arm geometry, world object) pair. It can be
  shared by threads.
- What a query writes is its own: a broadphase pool (Pinocchio's, over
  coal.DynamicAABBTreeCollisionManager, ~2 ms a manager to make; one per Coal thread) for the batched verdicts, and a
  `PandaCollisionScratch` (Data, GeometryData, manager, callback) to name a colliding pair.

Per configuration Pinocchio runs forward kinematics, the geometry placements and the broadphase
update, then the narrow phase only for active pairs whose AABBs overlap: about 9 us in C++,
so 25 trajectories x 64 waypoints with their sub-steps (~4800 configurations, 20 objects)
take ~45 ms on the 2-core dev CPU (bench/panda_collision_timing.py).

Between waypoints the path is linear in joint space and is checked at sub-steps dense enough
that no point of the arm moves more than `check_step` between two checks. The bound: while
joint i turns by dq_i, a point moves at most |dq_i| * (its distance from joint i's axis), so
a segment moves any point by at most sum_i |dq_i| r_i, where r_i bounds the axis distance of
every point carried by joint i, in every configuration (`joint_reach`). Where the covering
spheres' clearance proves a segment clear of every object (`substeps`), a sharper bound from
every point's speed at the segment's two ends (models.panda_travel) sets them instead.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Sequence

import coal
import numpy as np
import pinocchio as pin

from .arrays import batched_paths
from .panda import PandaModel, panda_model
from .panda_kinematics import kinematics_of
from .panda_travel import SegmentTravel, joint_reach, segment_travel
from .oriented import Cylinder
from .scenes import Box, Obstacle, Sphere

__all__ = ["WorldSphere", "WorldBox", "WorldCylinder", "WorldObject", "world_objects", "inflated", "joint_reach",
           "PandaCollisionReport", "PandaCollisionChecker", "PandaCollisionScratch", "CHECK_STEP"]

CHECK_STEP = 0.01   # m: the most any point of the arm moves between two checked configurations
# m: how far outside the covering spheres a point of the solids Coal checks may lie, taken twice
# over: tests/test_panda_kinematics.py certifies every hull's and box's surface within half of it
SPHERE_SLACK = 0.003
# Coal's threads per batched call (Pinocchio's OpenMP loop, one broadphase manager each, ~2 ms to
# make): the machine's cores, at most MAX_COAL_THREADS, for batches of PARALLEL_FROM configurations
# or more (25 trajectories x 64 waypoints were ~23,000 with the joint reach's sub-steps: 215 ms on one core of
# the 2-core dev CPU, 105 ms on two); one in a forked child, where the parent's OpenMP threads are
# gone (a parallel call there waits for them forever) and each worker is meant to hold one core.
# A setting (the service's FLOWMP_COAL_THREADS, set_coal_threads) or OMP_NUM_THREADS replaces the
# default: Pinocchio sets OpenMP's thread count itself, so the environment alone would not hold.
MAX_COAL_THREADS = 4
PARALLEL_FROM = 1024
_CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
_forked = [False]
_setting: list[int | None] = [None]
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=lambda: _forked.__setitem__(0, True))


def set_coal_threads(threads: int | None) -> None:
    """Coal's threads for a large batched check in this process (None: the default)."""
    if threads is not None and threads < 1:
        raise ValueError(f"Coal threads must be >= 1, got {threads}")
    _setting[0] = threads


@contextmanager
def _torch_threads_kept():
    """Pinocchio's parallel call sets OpenMP's thread count for the calling thread and leaves it
    there, and torch's intra-op threads read the same count: put torch's back afterwards."""
    import torch

    previous = torch.get_num_threads()
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def coal_threads(configurations: int) -> int:
    """Coal's threads for a batched call over `configurations` configurations."""
    if _forked[0] or configurations < PARALLEL_FROM:
        return 1
    if _setting[0] is not None:
        return _setting[0]
    omp = os.environ.get("OMP_NUM_THREADS", "")
    return max(1, int(omp) if omp.isdigit() and int(omp) > 0 else min(MAX_COAL_THREADS, _CORES))
IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _placement(center, orientation=IDENTITY) -> pin.SE3:
    x, y, z, w = (float(c) for c in orientation)    # ROS order [x, y, z, w]
    quaternion = pin.Quaternion(w, x, y, z)
    if not quaternion.norm() > 1e-9:
        raise ValueError(f"orientation {orientation} is no rotation")
    quaternion.normalize()
    return pin.SE3(quaternion.matrix(), np.asarray(center, dtype=np.float64).reshape(3))


@dataclass(frozen=True)
class WorldSphere:
    center: tuple[float, float, float]
    radius: float

    def geometry(self):
        return coal.Sphere(float(self.radius))

    def placement(self) -> pin.SE3:
        return _placement(self.center)


@dataclass(frozen=True)
class WorldBox:
    """`size`: full edge lengths along the box's own axes; `orientation`: unit quaternion
    [x, y, z, w] (ROS order) of those axes in the world."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = IDENTITY

    def geometry(self):
        return coal.Box(*(float(s) for s in self.size))

    def placement(self) -> pin.SE3:
        return _placement(self.center, self.orientation)


@dataclass(frozen=True)
class WorldCylinder:
    """A solid cylinder along its own z axis, `length` long, centred at `center`."""

    center: tuple[float, float, float]
    radius: float
    length: float
    orientation: tuple[float, float, float, float] = IDENTITY

    def geometry(self):
        return coal.Cylinder(float(self.radius), float(self.length))

    def placement(self) -> pin.SE3:
        return _placement(self.center, self.orientation)


WorldObject = WorldSphere | WorldBox | WorldCylinder


def inflated(objects: Sequence[WorldObject], margin: float) -> tuple[WorldObject, ...]:
    """Each object grown by `margin` on every side: a sphere's radius, a box's edges (by 2
    margins), a cylinder's radius and length. Each contains every point within `margin` of
    the original, so a configuration free of them keeps that clearance."""
    if margin <= 0:
        return tuple(objects)
    grow = {WorldSphere: lambda o: WorldSphere(o.center, o.radius + margin),
            WorldBox: lambda o: WorldBox(o.center, tuple(s + 2 * margin for s in o.size), o.orientation),
            WorldCylinder: lambda o: WorldCylinder(o.center, o.radius + margin, o.length + 2 * margin, o.orientation)}
    return tuple(grow[type(o)](o) for o in objects)


def world_objects(obstacles: Sequence[Obstacle]) -> tuple[WorldObject, ...]:
    """3-D scene obstacles (models.scenes: spheres, boxes, cylinders; orientations kept) as world objects."""
    out: list[WorldObject] = []
    for o in obstacles:
        if len(o.center) != 3:
            raise ValueError(f"the Panda's world is 3-D, got {o!r}")
        if isinstance(o, Sphere):
            out.append(WorldSphere(tuple(o.center), float(o.radius)))
        elif isinstance(o, Box):
            out.append(WorldBox(tuple(o.center), tuple(o.size), tuple(o.orientation or IDENTITY)))
        elif isinstance(o, Cylinder):
            out.append(WorldCylinder(tuple(o.center), float(o.radius), float(o.length), tuple(o.orientation or IDENTITY)))
        else:
            raise TypeError(f"no world object for {type(o).__name__}")
    return tuple(out)


@dataclass(frozen=True)
class PandaCollisionReport:
    """Batched result, one entry per trajectory.

    collision_free:  (N,) no checked configuration collides
    first_collision: (N,) first segment k (waypoint k -> k+1) with a colliding configuration,
                     -1 if free; waypoint k >= 1 counts to segment k - 1 (models.collision's rule)
    first_at:        (N,) where along the path: waypoint index plus the fraction of the segment
                     (12.25: a quarter of the way from waypoint 12 to 13), NaN if free
    pairs:           per trajectory, the first colliding pair's geometry names (an arm
                     geometry and another, or "world_<k>_<kind>"), None if free or non-finite
    checked:         (N,) configurations checked (up to the first collision)
    """

    collision_free: np.ndarray
    first_collision: np.ndarray
    first_at: np.ndarray
    pairs: tuple[tuple[str, str] | None, ...]
    checked: np.ndarray


@dataclass(frozen=True, eq=False)
class PandaCollisionChecker:
    """The immutable, shareable part: the arm and world objects in one Pinocchio GeometryModel
    with their collision pairs, the names of the pairs and the sub-steps' motion bounds."""

    objects: Sequence[WorldObject] = ()
    check_step: float = CHECK_STEP
    panda: PandaModel = field(default_factory=panda_model, repr=False)
    _geometry: pin.GeometryModel = field(init=False, repr=False)
    _pair_names: tuple[tuple[str, str], ...] = field(init=False, repr=False)
    _travel: SegmentTravel = field(init=False, repr=False)

    def __post_init__(self):
        if not self.check_step > 0:
            raise ValueError(f"check_step must be > 0, got {self.check_step}")
        objects = tuple(self.objects)
        geometry = self.panda.solid_model.copy()   # keeps the SRDF-filtered self pairs
        arm = range(geometry.ngeoms)
        for k, o in enumerate(objects):
            kind = type(o).__name__.removeprefix("World").lower()
            obj = pin.GeometryObject(f"world_{k}_{kind}", 0, 0, o.placement(), o.geometry())
            index = geometry.addGeometryObject(obj)
            for g in arm:
                geometry.addCollisionPair(pin.CollisionPair(g, index))
        names = tuple((geometry.geometryObjects[p.first].name, geometry.geometryObjects[p.second].name)
                      for p in geometry.collisionPairs)
        travel = segment_travel() if self.panda is panda_model() else SegmentTravel.build(self.panda, kinematics_of(self.panda))
        set_ = object.__setattr__  # frozen: the derived parts are set once, here
        set_(self, "objects", objects)
        set_(self, "check_step", float(self.check_step))
        set_(self, "_geometry", geometry)
        set_(self, "_pair_names", names)
        set_(self, "_travel", travel)

    @property
    def reach(self) -> np.ndarray:
        """(7,) joint_reach of the arm: metres a point may move per radian of each joint."""
        return self._travel.reach.axis

    def pair_names(self, pair_index: int) -> tuple[str, str]:
        return self._pair_names[pair_index]

    # -- configurations -----------------------------------------------------------------------
    def configurations_in_collision(self, q) -> np.ndarray:
        """(M, 7) -> (M,) bool: Coal's verdict (self-collision or a world object) per configuration,
        in one C++ call; a non-finite configuration counts as colliding."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.panda.dof)
        out = ~np.isfinite(q).all(axis=1)
        if not out.all():
            threads = coal_threads(int((~out).sum()))
            pool = pin.BroadPhaseManagerPool_DynamicAABBTreeCollisionManager(self.panda.model, self._geometry, threads)
            with _torch_threads_kept():
                verdict = pin.computeCollisionsInParallel(threads, pool, np.asfortranarray(q[~out].T), True, False)
            out[~out] = np.asarray(verdict, dtype=bool)
        return out

    def colliding_pair(self, q) -> tuple[str, str] | None:
        """The first colliding pair Coal finds at configuration q (7,), None when free."""
        scratch = PandaCollisionScratch(self)
        return self._pair_names[scratch.pair_index()] if scratch.hit(np.asarray(q, dtype=np.float64)) else None

    # -- trajectories --------------------------------------------------------------------------
    def substeps(self, q, clearance=None) -> np.ndarray:
        """(N, L - 1) configurations checked per segment: ceil(travel / check_step), >= 1, travel
        bounding how far any point of the arm moves on the segment.

        Without `clearance`, travel is the joint reach's sum_i |dq_i| r_i. `clearance` (N, L)
        must be the covering spheres' clearance from this checker's own objects at each waypoint
        (PandaChecker passes PandaClearance's; less SPHERE_SLACK it is a lower bound on the
        distance of the arm's surface, certified for the shipped arm and spheres only; the base's
        spheres are left out, as the base never moves and the waypoints' checks see it). Being
        about the surface, the argument below relies on Coal checking the waypoints as solids:
        an object cannot get inside a link without crossing its surface. A point that moves at most M on a segment stays within s M of where it
        started and (1 - s) M of where it ends, so no point can touch an object anywhere on the
        segment when the two ends' clearances add up to more than M. There the sharper bound of
        models.panda_travel sets the sub-steps: they still keep every point within check_step
        between checks, and are there to find self-collision, now sampled more thinly than
        with the joint reach (the benchmark's re-check, at the joint reach's sub-steps, found
        none missed). Every other segment, where an object is near, keeps the joint reach's
        sub-steps: with the sharper bound there too, the re-check found 31 of 16,904 valid
        trajectories touching an object by 0.1-1.2 mm between two checks. Non-finite segments
        get 1 (their configuration is reported in collision)."""
        q = batched_paths(q)
        travel = self._travel.joint_reach_bound(q)                               # (N, L - 1) metres
        if clearance is not None:
            clearance = np.asarray(clearance, dtype=np.float64).reshape(q.shape[:2]) - SPHERE_SLACK
            sharp = self._travel.bound(q)
            with np.errstate(invalid="ignore"):
                free = clearance[:, :-1] + clearance[:, 1:] > sharp
            travel = np.where(free, sharp, travel)
        with np.errstate(invalid="ignore"):
            steps = np.ceil(np.nan_to_num(travel, nan=0.0, posinf=0.0) / self.check_step)
        return np.maximum(steps, 1).astype(np.int64)

    def dense_configurations(self, q, clearance=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Waypoints and sub-steps of (N, L, 7) trajectories in path order: configurations (P, 7),
        trajectory index (P,) and position along the path (P,), waypoint index + fraction.
        Segment k gets `substeps` evenly spaced configurations from waypoint k on; the last
        waypoint closes each trajectory."""
        q = batched_paths(q)
        n, length, d = q.shape
        if length == 1:
            return q[:, 0].copy(), np.arange(n), np.zeros(n)
        steps = self.substeps(q, clearance)
        count = steps.copy()
        count[:, -1] += 1                                                      # the last waypoint
        flat = np.repeat(np.arange(n * (length - 1)), count.reshape(-1))
        offsets = np.cumsum(count.reshape(-1)) - count.reshape(-1)
        j = np.arange(len(flat)) - np.repeat(offsets, count.reshape(-1))
        frac = j / steps.reshape(-1)[flat]
        start = q[:, :-1].reshape(-1, d)
        delta = np.diff(q, axis=1).reshape(-1, d)
        configs = start[flat] + frac[:, None] * delta[flat]
        return configs, flat // (length - 1), flat % (length - 1) + frac

    def check(self, q, clearance=None) -> PandaCollisionReport:
        """Collision report for (N, L, 7) joint trajectories, linear between waypoints; `clearance`
        (N, L), optional: the covering spheres' clearance at the waypoints (`substeps`).

        Every trajectory is checked in path order at its dense configurations and stops at the
        first one in collision (a non-finite configuration counts as one, unchecked). All
        trajectories go to Coal in one C++ call (Pinocchio's computeCollisionsInParallel on
        `coal_threads` threads, over a broadphase pool made for this call): a call per configuration
        from Python cost 1.6x as much. Only a trajectory that collides is checked again, at
        its first colliding configuration, for the pair. Safe to call from several threads on
        one checker: each call has its own pool and scratch."""
        q = batched_paths(q)
        n = q.shape[0]
        if q.shape[2] != self.panda.dof:
            raise ValueError(f"expected (N, L, {self.panda.dof}) joint trajectories, got {q.shape}")
        configs, traj, where = self.dense_configurations(q, clearance)
        bounds = np.searchsorted(traj, np.arange(n + 1))
        finite = np.isfinite(configs).all(axis=1)
        # each trajectory up to (not including) its first non-finite configuration
        ends = bounds[1:].copy()
        for i in np.flatnonzero(np.add.reduceat(~finite, bounds[:-1]) > 0):
            ends[i] = bounds[i] + int(np.argmin(finite[bounds[i]:bounds[i + 1]]))
        first_at = np.full(n, np.nan)
        pairs: list[tuple[str, str] | None] = [None] * n
        checked = ends - bounds[:-1]
        todo = [i for i in range(n) if ends[i] > bounds[i]]
        if todo:
            threads = min(coal_threads(int(checked.sum())), len(todo))
            pool = pin.BroadPhaseManagerPool_DynamicAABBTreeCollisionManager(self.panda.model, self._geometry, threads)
            batches = [np.asfortranarray(configs[bounds[i]:ends[i]].T) for i in todo]
            with _torch_threads_kept():
                verdicts = pin.computeCollisionsInParallel(threads, pool, batches, True)
            scratch = None
            for i, verdict in zip(todo, verdicts):
                hits = np.flatnonzero(np.asarray(verdict, dtype=bool))
                if len(hits):
                    p = int(bounds[i]) + int(hits[0])
                    scratch = scratch or PandaCollisionScratch(self)
                    scratch.hit(configs[p])
                    first_at[i], pairs[i], checked[i] = where[p], self._pair_names[scratch.pair_index()], hits[0] + 1
        for i in np.flatnonzero(np.isnan(first_at) & (ends < bounds[1:])):
            first_at[i], checked[i] = where[ends[i]], ends[i] - bounds[i] + 1
        hit = ~np.isnan(first_at)
        at = np.nan_to_num(first_at)
        # a waypoint k >= 1 (a whole number) belongs to the segment that ends there
        segment = np.where(at == np.floor(at), np.maximum(at - 1, 0), np.floor(at))
        segment = np.where(hit, segment, -1).astype(np.int64)
        return PandaCollisionReport(~hit, segment, first_at, tuple(pairs), checked.astype(np.int64))


class PandaCollisionScratch:
    """The per-call buffers of one PandaCollisionChecker query (Pinocchio's Data to its Model):
    kinematics data, geometry data and the broadphase manager over them. One thread at a
    time; never shared."""

    __slots__ = ("_model", "_data", "_geometry_data", "_manager", "_callback")

    def __init__(self, checker: PandaCollisionChecker):
        self._model = checker.panda.model
        self._data = self._model.createData()
        self._geometry_data = checker._geometry.createData()
        self._manager = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(
            self._model, checker._geometry, self._geometry_data)
        # stops at the first colliding pair and remembers it (Coal's collide re-inits it each call)
        self._callback = pin.CollisionCallBackDefault(checker._geometry, self._geometry_data, True)

    def hit(self, q: np.ndarray) -> bool:
        """Coal's verdict at configuration q (7,), stopping at the first colliding pair."""
        return bool(pin.computeCollisions(self._model, self._data, self._manager, self._callback, q))

    def pair_index(self) -> int:
        """The colliding pair of the last `hit` that returned True."""
        return int(self._callback.collisionPairIndex)
