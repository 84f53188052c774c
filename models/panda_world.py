"""The Panda's world as the planner's stages see it (ARCHITECTURE.md §5, §6): the same three
interfaces the point robots' stages use, over joint configurations instead of points.

- `PandaClearance`, for the polish, the smoothing and the guidance: `count`, `distance(q)` and
  `distance_with_gradient(q)` over configurations (..., 7). The clearance is the covering
  spheres' (`models.panda_kinematics`): min over spheres of sdf(centre) - radius against the
  world objects' torch signed distance; less SPHERE_SLACK (models.panda_collision) a lower
  bound on the arm's own distance (the spheres hold every link's surface to within it). Its gradient in q is the nearest sphere's: the obstacle's unit direction
  at its centre through the centre's Jacobian (an analytic chain rule, no autograd graph).
  Self-collision is not in it: Coal judges that.
- `PandaChecker`, for the endpoint check and the verdict: `check(q)` -> a
  `models.collision.CollisionReport` (Coal through Pinocchio, `models.panda_collision`, at every
  waypoint and its 1 cm sub-steps, fewer where the spheres' clearance proves a segment clear of
  the objects; `min_clearance` the spheres' clearance at the waypoints, +inf without world
  objects) and `points_in_collision(configurations)`.
- `PandaStateChecker`, for OMPL in the fallback's forked children: one configuration is
  valid when it is inside the joint limits and Coal finds it free (self and world).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from .arrays import batched_paths
from .deadline import NO_DEADLINE, Deadline
from .collision import PAIR_BUDGET, CollisionReport, checked_in_chunks
from .panda_collision import PandaCollisionChecker, PandaCollisionScratch, inflated, world_objects
from .panda_kinematics import PandaKinematics, joint_poses, panda_kinematics, sphere_groups, sphere_jacobian_at
from .robots import Robot
from .scenes import Obstacle, ObstacleTensors, signed_distance, signed_distance_with_gradient

__all__ = ["PandaClearance", "PandaChecker", "PandaStateChecker"]

_CHUNK = 4096  # configurations per batch in the clearance, at most
# m: the polish, the smoothing and the guidance read clearances below their levels (polish margin
# 2 cm, smoothing keep 1 cm and room 5 cm, guidance margin 3 cm; tests/test_panda_world.py holds
# the cap above them): beyond it they are equal, and the spheres of a joint whose ball is this far
# from every object are not measured (at 0.25 m the Panda plans' in-process p50 was 1.5-1.7x)
POLISH_CAP = 0.06


def _chunk(spheres: int, obstacles: int) -> int:
    """Configurations per batch: each holds a few (configurations x spheres x obstacles) arrays,
    so the batch shrinks with the obstacle count (models.collision.PAIR_BUDGET pairs)."""
    return int(min(_CHUNK, max(16, PAIR_BUDGET // max(1, spheres * obstacles))))


class PandaClearance:
    """The world objects as the polish, the smoothing and the guidance see them from the arm:
    the covering spheres' clearance over configurations, and its gradient in the joints.

    Clearances are exact up to `cap` and `cap` beyond it. The sdf is 1-Lipschitz, so a joint's
    spheres, all inside a ball of radius rho about b in its frame, are at least sdf(b) - rho
    away: only the (configuration, joint) pairs where that bound is below the cap are measured
    sphere by sphere (fewer distances where the arm is far from the objects)."""

    def __init__(self, obstacles: Sequence[Obstacle], device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, kin: PandaKinematics | None = None, cap: float = math.inf):
        self.tensors = ObstacleTensors.from_obstacles(tuple(obstacles), 3, device, dtype)
        self.kin = kin or panda_kinematics()
        self.dof = self.kin.dof
        self.cap = float(cap)
        self.groups = sphere_groups(self.kin, dtype)

    @property
    def count(self) -> int:
        return self.tensors.count

    def _flat(self, q: torch.Tensor) -> torch.Tensor:
        if q.shape[-1] != self.dof:
            raise ValueError(f"expected configurations (..., {self.dof}), got {tuple(q.shape)}")
        return q.reshape(-1, self.dof).to(self.tensors.sphere_radii.dtype)

    def _nearest(self, part: torch.Tensor):
        """For configurations (B, 7): clearance (B,) capped and the nearest sphere (B,) (meaningful
        where the clearance is below the cap); and the joint poses."""
        rotation, translation = joint_poses(part, self.kin)
        n = len(part)
        best = part.new_full((n,), self.cap)
        nearest = torch.zeros(n, dtype=torch.long)
        for g in self.groups:
            r, t = rotation[:, g.joint], translation[:, g.joint]
            ball = (r @ g.centre) + t
            rows = torch.nonzero(signed_distance(ball, self.tensors) - g.reach < best).flatten()
            if not len(rows):
                continue
            centres = torch.einsum("nij,sj->nsi", r[rows], g.local) + t[rows, None]     # (n, S, 3)
            clear, k = (signed_distance(centres, self.tensors) - g.radii).min(dim=1)
            closer = clear < best[rows]
            rows, k = rows[closer], k[closer]
            best[rows] = clear[closer]
            nearest[rows] = g.index[k]
        return best, nearest, (rotation, translation)

    def distance(self, q: torch.Tensor) -> torch.Tensor:
        """Sphere clearance (...) of configurations (..., 7), in q's dtype, at most `cap`."""
        flat = self._flat(q)
        if not len(flat) or not self.count:
            return torch.full(q.shape[:-1], math.inf if not self.count else self.cap, dtype=q.dtype)
        out = torch.cat([self._nearest(part)[0] for part in flat.split(_chunk(len(self.kin.radii), self.count))])
        return out.reshape(q.shape[:-1]).to(q.dtype)

    def distance_with_gradient(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sphere clearance (...) and its gradient in the joints (..., 7): the nearest sphere's
        centre moved along the obstacle's unit direction (zero at and beyond the cap, and where
        there is no obstacle). The direction is measured at the nearest sphere alone, once it is
        known (measured with the distances of every sphere, it cost half of the polish)."""
        flat = self._flat(q)
        if not len(flat) or not self.count:
            return (torch.full(q.shape[:-1], math.inf if not self.count else self.cap, dtype=q.dtype),
                    torch.zeros_like(q))
        clear, grad = [], []
        for part in flat.split(_chunk(len(self.kin.radii), self.count)):
            best, nearest, poses = self._nearest(part)
            g = torch.zeros_like(part)
            near = torch.nonzero(best < self.cap).flatten()
            if len(near):
                centre, jacobian = sphere_jacobian_at(poses[0][near], poses[1][near], nearest[near], self.kin)
                direction = signed_distance_with_gradient(centre, self.tensors)[1]          # (n, 3)
                g[near] = (direction.unsqueeze(1) @ jacobian).squeeze(1)
            clear.append(best)
            grad.append(g)
        return (torch.cat(clear).reshape(q.shape[:-1]).to(q.dtype),
                torch.cat(grad).reshape(q.shape).to(q.dtype))


@dataclass(frozen=True, eq=False)
class PandaChecker:
    """The Panda's verdict with the interface of `models.collision.CollisionChecker`: built once
    per request, immutable, shareable by threads (the exact checker makes its buffers per call)."""

    robot: Robot
    obstacles: Sequence[Obstacle]
    exact: PandaCollisionChecker = field(init=False, repr=False)
    _clearance: PandaClearance = field(init=False, repr=False)

    def __post_init__(self):
        obstacles = tuple(self.obstacles)
        set_ = object.__setattr__  # frozen: the derived parts are set once, here
        set_(self, "obstacles", obstacles)
        set_(self, "exact", PandaCollisionChecker(world_objects(obstacles), check_step=self.robot.check_step))
        set_(self, "_clearance", PandaClearance(obstacles, dtype=torch.float64))

    def points_in_collision(self, points: np.ndarray) -> np.ndarray:
        """(M, 7) configurations -> (M,) bool: Coal's verdict, self-collision included."""
        return self.exact.configurations_in_collision(points)

    def clearance(self, q: np.ndarray) -> np.ndarray:
        """The covering spheres' clearance (float64) of configurations (..., 7); -inf where a
        configuration is not finite (the spheres' sdf would read it as far from everything)."""
        q = np.asarray(q, dtype=np.float64)
        out = np.nan_to_num(self._clearance.distance(torch.from_numpy(q)).numpy(), nan=-np.inf)
        return np.where(np.isfinite(q).all(axis=-1), out, -np.inf)

    def check(self, q: np.ndarray, deadline: Deadline = NO_DEADLINE) -> CollisionReport:
        """Coal's report on (N, L, 7) trajectories (every waypoint and sub-step), with the spheres'
        smallest clearance at the waypoints as `min_clearance` (+inf without world objects);
        a chunk of trajectories at a time, the deadline checked between (checked_in_chunks)."""
        return checked_in_chunks(self._check, np.asarray(q, dtype=np.float64), deadline)

    def _check(self, q: np.ndarray) -> CollisionReport:
        q = batched_paths(q)
        # the waypoints' clearance first: where it proves a segment clear of every object, Coal's
        # sub-steps there need only find self-collision (PandaCollisionChecker.substeps)
        clearance = self.clearance(q) if self._clearance.count else np.full(q.shape[:2], np.inf)
        report = self.exact.check(q, clearance=clearance)
        return CollisionReport(report.collision_free, clearance.min(axis=1), report.first_collision)


class PandaStateChecker:
    """OMPL's validity of one configuration: inside the joint limits and free, self and world
    (Coal through Pinocchio, stopping at the first colliding pair), the world objects grown by
    `margin` (panda_collision.inflated): a path kept that far from them is more likely to
    survive the finish's fit and polish than one that grazes an object between OMPL's checks. One per
    planning process."""

    def __init__(self, robot: Robot, obstacles: Sequence[Obstacle], margin: float = 0.0):
        self.dim = robot.dof
        self.lower = np.asarray(robot.lower, dtype=np.float64)
        self.upper = np.asarray(robot.upper, dtype=np.float64)
        self.checker = PandaCollisionChecker(inflated(world_objects(tuple(obstacles)), margin))
        self._scratch = PandaCollisionScratch(self.checker)
        self._bounds = tuple(zip(self.lower.tolist(), self.upper.tolist()))

    def valid_point(self, q) -> bool:
        return self._valid(np.asarray(q, dtype=np.float64).reshape(self.dim).tolist())

    def __call__(self, state) -> bool:
        """OMPL's call, once per state."""
        return self._valid([state[i] for i in range(self.dim)])

    def _valid(self, values: list[float]) -> bool:
        """The limits compared in Python, not numpy (measured on the 2-core CPU: 20 instead of
        27 us a state, Coal's verdict ~12.6 of them), then Coal's verdict."""
        for x, (low, high) in zip(values, self._bounds):
            if not low <= x <= high:  # also rejects nan
                return False
        return not self._scratch.hit(np.array(values))
