"""The benchmark's own re-check of a Panda trajectory the service called valid: Pinocchio and
Coal directly, not the service's checker (`models.panda_collision`).

One Pinocchio GeometryModel holds the arm's solid geometry (its SRDF self pairs) and every
object (a Coal shape at its placement, a pair with every arm geometry). A trajectory passes when
it starts at the start, ends at the goal (or within the pose tolerance of the goal pose), stays
within the joint, velocity and acceleration limits, and no configuration collides: every
waypoint and sub-steps dense enough that no point of the arm moves more than CHECK_STEP between
two checks (the per-joint reach bound of `joint_reach`)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pinocchio as pin

from flowmp.models.panda import panda_model
from flowmp.models.panda_collision import joint_reach
from flowmp.models.panda_ik import pose_errors
from flowmp.models.scenes import Obstacle

__all__ = ["PandaRecheck", "RecheckVerdict"]

CHECK_STEP = 0.01      # m
ENDS_ATOL = 1e-6       # rad
LIMIT_SLACK = 1e-6     # relative, on the dynamic limits


@dataclass(frozen=True)
class RecheckVerdict:
    sound: bool
    reason: str = ""   # the first thing that failed, "" when sound


class PandaRecheck:
    def __init__(self, obstacles: Sequence[Obstacle]):
        self.panda = panda_model()
        self.geometry = self.panda.solid_model.copy()
        arm = self.geometry.ngeoms
        for k, o in enumerate(obstacles):
            placement = o.coal_placement(3)
            index = self.geometry.addGeometryObject(pin.GeometryObject(
                f"object_{k}", 0, 0, pin.SE3(np.array(placement.getRotation()), np.array(placement.getTranslation())),
                o.coal_shape(3)))
            for g in range(arm):
                self.geometry.addCollisionPair(pin.CollisionPair(g, index))
        self.data, self.geometry_data = self.panda.model.createData(), self.geometry.createData()
        self.reach = joint_reach(self.panda)

    def collides(self, q: np.ndarray) -> bool:
        return bool(pin.computeCollisions(self.panda.model, self.data, self.geometry, self.geometry_data, q, True))

    def dense(self, q: np.ndarray) -> np.ndarray:
        out = [q[:1]]
        for a, b in zip(q[:-1], q[1:]):
            n = max(1, math.ceil(float(np.abs(b - a) @ self.reach) / CHECK_STEP))
            out.append(a + np.arange(1, n + 1)[:, None] / n * (b - a))
        return np.concatenate(out)

    def verdict(self, traj, start: np.ndarray, goal: np.ndarray | None = None, goal_pose=None) -> RecheckVerdict:
        """`traj` a client Trajectory; `goal` a configuration, or `goal_pose` (position, [x, y, z, w],
        position and orientation tolerances)."""
        q, qd, qdd = (np.asarray(getattr(traj, k), dtype=np.float64) for k in ("q", "qd", "qdd"))
        p = self.panda
        if not np.allclose(q[0], start, atol=ENDS_ATOL):
            return RecheckVerdict(False, "start")
        if goal is not None and not np.allclose(q[-1], goal, atol=ENDS_ATOL):
            return RecheckVerdict(False, "goal")
        if goal_pose is not None:
            position, orientation, tol_p, tol_o = goal_pose
            err_p, err_o = (float(e[0]) for e in pose_errors(q[-1:], position, orientation))
            if err_p > tol_p or err_o > tol_o:
                return RecheckVerdict(False, f"goal pose off by {err_p:.4f} m, {err_o:.4f} rad")
        if np.any(q < p.lower - 1e-9) or np.any(q > p.upper + 1e-9):
            return RecheckVerdict(False, "joint limits")
        if np.any(np.abs(qd) > p.max_velocity * (1 + LIMIT_SLACK)):
            return RecheckVerdict(False, "velocity limits")
        if np.any(np.abs(qdd) > p.max_acceleration * (1 + LIMIT_SLACK)):
            return RecheckVerdict(False, "acceleration limits")
        dense = self.dense(q)
        hits = np.flatnonzero(self.collisions(dense))
        if len(hits):
            return RecheckVerdict(False, f"collision at dense configuration {int(hits[0])} of {len(dense)}")
        return RecheckVerdict(True)

    def collisions(self, configurations: np.ndarray) -> np.ndarray:
        """(M,) bool for configurations (M, 7): this geometry model's verdict per configuration, in
        one C++ loop (Pinocchio's computeCollisionsInParallel over a broadphase pool of one)."""
        pool = pin.BroadPhaseManagerPool_DynamicAABBTreeCollisionManager(self.panda.model, self.geometry, 1)
        return np.asarray(pin.computeCollisionsInParallel(1, pool, np.asfortranarray(configurations.T), True),
                          dtype=bool)
