"""The Panda's world as the planner's stages see it (ARCHITECTURE.md §5, §6): the same three
interfaces the point robots' stages use, over joint configurations instead of points.

- `PandaClearance`, for the polish, the smoothing and the guidance: `count`, `distance(q)` and
  `distance_with_gradient(q)` over configurations (..., 7). The clearance is the covering
  spheres' (`models.panda_kinematics`): min over spheres of sdf(centre) - radius against the
  world objects' torch signed distance, a lower bound on the arm's own distance (the spheres
  hold every link). Its gradient in q is the nearest sphere's: the obstacle's unit direction
  at its centre through the centre's Jacobian (an analytic chain rule, no autograd graph).
  Self-collision is not in it: Coal judges that.
- `PandaChecker`, for the endpoint check and the verdict: `check(q)` -> a
  `models.collision.CollisionReport` (Coal through Pinocchio, `models.panda_collision`, at every
  waypoint and its 1 cm sub-steps; `min_clearance` the spheres' clearance at the waypoints,
  +inf without world objects) and `points_in_collision(configurations)`.
- `PandaStateChecker`, for OMPL in the fallback's forked children: one configuration is
  valid when it is inside the joint limits and Coal finds it free (self and world).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from .collision import PAIR_BUDGET, CollisionReport
from .panda_collision import PandaCollisionChecker, PandaCollisionScratch, world_objects
from .panda_kinematics import PandaKinematics, panda_kinematics, sphere_centers, sphere_jacobian
from .robots import Robot
from .scenes import Obstacle, ObstacleTensors, signed_distance, signed_distance_with_gradient

__all__ = ["PandaClearance", "PandaChecker", "PandaStateChecker"]

_CHUNK = 4096  # configurations per batch (75 spheres each) in the clearance, at most


def _chunk(spheres: int, obstacles: int) -> int:
    """Configurations per batch: each holds a few (configurations x spheres x obstacles) arrays,
    so the batch shrinks with the obstacle count (models.collision.PAIR_BUDGET pairs)."""
    return int(min(_CHUNK, max(16, PAIR_BUDGET // max(1, spheres * obstacles))))


class PandaClearance:
    """The world objects as the polish, the smoothing and the guidance see them from the arm:
    the covering spheres' clearance over configurations, and its gradient in the joints."""

    def __init__(self, obstacles: Sequence[Obstacle], device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, kin: PandaKinematics | None = None):
        self.tensors = ObstacleTensors.from_obstacles(tuple(obstacles), 3, device, dtype)
        self.kin = kin or panda_kinematics()
        self.dof = self.kin.dof

    @property
    def count(self) -> int:
        return self.tensors.count

    def _flat(self, q: torch.Tensor) -> torch.Tensor:
        if q.shape[-1] != self.dof:
            raise ValueError(f"expected configurations (..., {self.dof}), got {tuple(q.shape)}")
        return q.reshape(-1, self.dof).to(self.tensors.sphere_radii.dtype)

    def distance(self, q: torch.Tensor) -> torch.Tensor:
        """Sphere clearance (...) of configurations (..., 7), in q's dtype."""
        flat = self._flat(q)
        radii = self.kin.radii.to(flat)
        chunk = _chunk(len(radii), self.count)
        out = torch.cat([(signed_distance(sphere_centers(part, self.kin), self.tensors) - radii).amin(dim=-1)
                         for part in flat.split(chunk)]) if len(flat) else flat.new_zeros(0)
        return out.reshape(q.shape[:-1]).to(q.dtype)

    def distance_with_gradient(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sphere clearance (...) and its gradient in the joints (..., 7): the nearest sphere's
        centre moved along the obstacle's unit direction (zero where there is no obstacle)."""
        flat = self._flat(q)
        radii = self.kin.radii.to(flat)
        clear, grad = [], []
        for part in flat.split(_chunk(len(radii), self.count)):
            sdf, normal = signed_distance_with_gradient(sphere_centers(part, self.kin), self.tensors)
            best, nearest = (sdf - radii).min(dim=-1)                               # (B,), (B,)
            _, jacobian = sphere_jacobian(part, nearest, self.kin)                  # (B, 3, 7)
            direction = normal[torch.arange(len(part), device=part.device), nearest]  # (B, 3)
            clear.append(best)
            grad.append((direction.unsqueeze(1) @ jacobian).squeeze(1))
        if not clear:
            return flat.new_zeros(q.shape[:-1]).to(q.dtype), torch.zeros_like(q)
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
        """The covering spheres' clearance (float64) of configurations (..., 7); NaN -> -inf."""
        q = np.asarray(q, dtype=np.float64)
        return np.nan_to_num(self._clearance.distance(torch.from_numpy(q)).numpy(), nan=-np.inf)

    def check(self, q: np.ndarray) -> CollisionReport:
        """Coal's report on (N, L, 7) trajectories (every waypoint and sub-step), with the spheres'
        smallest clearance at the waypoints as `min_clearance` (+inf without world objects)."""
        q = np.asarray(q, dtype=np.float64)
        report = self.exact.check(q)
        if not self._clearance.count:
            clearance = np.full(len(report.collision_free), np.inf)
        else:
            clearance = self.clearance(q.reshape(len(report.collision_free), -1, q.shape[-1])).min(axis=1)
        return CollisionReport(report.collision_free, clearance, report.first_collision)


class PandaStateChecker:
    """OMPL's validity of one configuration: inside the joint limits and free, self and world
    (Coal through Pinocchio, stopping at the first colliding pair). One per planning process;
    `margin` is not used (Coal's verdict has none; the finish's polish keeps the clearance)."""

    def __init__(self, robot: Robot, obstacles: Sequence[Obstacle], margin: float = 0.0):
        self.dim = robot.dof
        self.lower = np.asarray(robot.lower, dtype=np.float64)
        self.upper = np.asarray(robot.upper, dtype=np.float64)
        self.checker = PandaCollisionChecker(world_objects(tuple(obstacles)))
        self._scratch = PandaCollisionScratch(self.checker)

    def valid_point(self, q) -> bool:
        q = np.asarray(q, dtype=np.float64).reshape(self.dim)
        if not (np.all(q >= self.lower) and np.all(q <= self.upper)):  # also rejects nan
            return False
        return not self._scratch.hit(q)

    def __call__(self, state) -> bool:
        return self.valid_point([state[i] for i in range(self.dim)])
