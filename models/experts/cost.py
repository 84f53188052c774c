"""What a CMA-ES population of via-points costs: the capped analytic signed distance, and
the collision / limit / clearance hinges, length and smoothness of the dense curve."""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch

from ..robots import Robot
from ..scenes import Obstacle
from ..splines import via_point_operators
from .config import ExpertConfig

__all__ = ["CappedField", "ViaPointProblem", "hinge_level"]


class CappedField:
    """Analytic signed distance (the formula of models.scenes.signed_distance), capped:
    `field(p)` = min(sdf(p), cap) exactly, which is all a hinge active below `cap` needs.

    The hot loop of the optimiser, so it is built for few torch operations:
    - spheres and boxes are one shape, a rounded box (centre c, half size h, radius r):
      sdf = |max(|p - c| - h, 0)| + min(max_i(|p - c| - h)_i, 0) - r (a sphere has h = 0,
      a box r = 0; an oriented box or a cylinder enters as the axis-aligned box holding it,
      conservative, and no shipped or random scene has one: `exact_rounded_box`);
    - a cell list: each point is tested only against the obstacles that can come within
      `cap` of its cell of a uniform grid (the sdf is 1-Lipschitz, so an obstacle whose
      distance from the cell centre is >= cap + half the cell diagonal cannot matter in the
      cell); the few points outside the grid are tested against all obstacles.
    """

    def __init__(self, obstacles: Sequence[Obstacle], dim: int, cap: float = math.inf,
                 lower: np.ndarray | None = None, upper: np.ndarray | None = None, pad: float = 0.25):
        self.dim, self.cap = dim, float(cap)
        rows = []
        for o in obstacles:
            center, half, radius = o.rounded_box()
            rows.append(list(center) + list(half) + [radius])
        packed = np.array(rows, dtype=np.float64).reshape(-1, 2 * dim + 1)
        self.count = len(packed)
        self.grid = None
        if self.count and math.isfinite(self.cap) and lower is not None:
            cells = 40 if dim == 2 else 16
            lo = np.asarray(lower, dtype=np.float64) - pad
            hi = np.asarray(upper, dtype=np.float64) + pad
            width = (hi - lo) / cells
            axes = [lo[i] + (np.arange(cells) + 0.5) * width[i] for i in range(dim)]
            centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
            reach = self.cap + 0.5 * float(np.linalg.norm(width)) + 1e-6
            near = self._sdf_np(centres, packed) < reach                                # (C, O)
            k = max(1, int(near.sum(axis=1).max()))
            table = np.full((len(centres), k), self.count, dtype=np.int64)              # pad: dummy
            for c in np.flatnonzero(near.any(axis=1)):
                idx = np.flatnonzero(near[c])
                table[c, :len(idx)] = idx
            dummy = np.concatenate([np.full(dim, 1e3), np.zeros(dim), [0.0]])[None]   # never nearest
            self.grid = (torch.tensor(lo, dtype=torch.float32), torch.tensor(1.0 / width, dtype=torch.float32),
                         cells, torch.tensor(cells ** np.arange(dim)[::-1].copy(), dtype=torch.int64),
                         torch.tensor(table))
            packed = np.concatenate([packed, dummy])
        self.packed = torch.tensor(packed, dtype=torch.float32)

    @staticmethod
    def _sdf_np(p: np.ndarray, packed: np.ndarray) -> np.ndarray:
        """(M, d), (O, 2d+1) -> per-obstacle distances (M, O), float64."""
        d = p.shape[-1]
        q = np.abs(p[:, None, :] - packed[:, :d]) - packed[:, d:2 * d]
        return (np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0) - packed[:, 2 * d])

    def _sdf(self, p: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """p (M, d), obs (M, K, 2d+1) or (K, 2d+1) -> min over the K obstacles (M,)."""
        d = self.dim
        q = (p[:, None, :] - obs[..., :d]).abs_().sub_(obs[..., d:2 * d])
        inside = q.amax(dim=-1).clamp_(max=0.0)
        dist = q.clamp_(min=0.0).square_().sum(dim=-1).sqrt_().add_(inside).sub_(obs[..., 2 * d])
        return dist.amin(dim=-1)

    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        """(M, d) float32 -> min(sdf, cap) (M,); +inf (capped) without obstacles."""
        p = p.to(torch.float32)
        if not self.count:
            return torch.full(p.shape[:1], self.cap)
        if self.grid is None:
            return self._sdf(p, self.packed).clamp_(max=self.cap)
        lo, inv, cells, stride, table = self.grid
        ij = ((p - lo) * inv).floor_()
        out = self._sdf(p, self.packed[table[(ij.clamp(0, cells - 1).long() * stride).sum(dim=-1)]])
        if float(ij.amin()) < 0 or float(ij.amax()) >= cells:
            o = ((ij < 0) | (ij >= cells)).any(dim=-1)
            out[o] = self._sdf(p[o], self.packed[:-1])
        return out.clamp_(max=self.cap)


def hinge_level(robot: Robot, cfg: ExpertConfig) -> float:
    """The distance below which the cost's hinges act: a field needs to be exact below it only."""
    return float(robot.collision_radius + max(cfg.hinge_margin, cfg.hard_margin))


class ViaPointProblem:
    """One context: via-points x (P, n_via * d) -> cost (P,), and curves for checks.

    field: configurations (M, d) -> distance (M,), exact below `hinge_level` (larger values may
    be capped). None: the point robot's CappedField of the obstacles; an arm passes its own
    (the Panda's covering spheres, `experts.panda.PandaSphereField`, radius 0)."""

    def __init__(self, robot: Robot, obstacles: Sequence[Obstacle], start: np.ndarray, goal: np.ndarray,
                 cfg: ExpertConfig, field: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.robot, self.cfg = robot, cfg
        self.d, self.n = robot.dof, cfg.n_via
        self.start, self.goal = start, goal
        self.hinge_level = hinge_level(robot, cfg)
        self.hard_level = float(robot.collision_radius + cfg.hard_margin)
        self.field = field if field is not None else CappedField(obstacles, robot.dof, cap=self.hinge_level,
                                                                 lower=robot.lower, upper=robot.upper)
        a0, _, a2 = via_point_operators(cfg.n_via, cfg.dense)
        f32 = torch.float32
        self.b0 = torch.tensor(a0[:, 1:-1], dtype=f32)
        self.b2 = torch.tensor(a2[:, 1:-1], dtype=f32)
        ends = np.stack([start, goal])
        self.c0 = torch.tensor(a0[:, [0, -1]] @ ends, dtype=f32)
        self.c2 = torch.tensor(a2[:, [0, -1]] @ ends, dtype=f32)
        self.lo = torch.tensor(robot.lower + cfg.limit_margin, dtype=f32)
        self.hi = torch.tensor(robot.upper - cfg.limit_margin, dtype=f32)

    def curve(self, x: np.ndarray) -> np.ndarray:
        """(P, n*d) -> dense curves (P, dense, d)."""
        v = torch.as_tensor(np.asarray(x, dtype=np.float32)).reshape(-1, self.n, self.d)
        return (torch.matmul(self.b0, v) + self.c0).numpy()

    def terms(self, x: np.ndarray) -> dict[str, np.ndarray]:
        with torch.no_grad():
            v = torch.as_tensor(np.asarray(x, dtype=np.float32)).reshape(-1, self.n, self.d)
            q = torch.matmul(self.b0, v) + self.c0                      # (P, L, d)
            qdd = torch.matmul(self.b2, v) + self.c2
            seg = (q[:, 1:] - q[:, :-1]).norm(dim=-1)                  # (P, L-1)
            length = seg.sum(dim=1)
            smooth = qdd.square().sum(dim=-1).mean(dim=1)
            sdf = self.field(q.reshape(-1, self.d)).reshape(q.shape[:2])
            out = (q - self.hi).clamp(min=0.0).sum(dim=-1).add_((self.lo - q).clamp(min=0.0).sum(dim=-1))
            hard = (self.hard_level - sdf).clamp_(min=0.0).add_(out)
            soft = (self.hinge_level - sdf).clamp_(min=0.0)
            # line integrals (a curve cannot lower them by speeding through an obstacle)
            w = torch.cat([seg[:, :1], seg[:, 1:] + seg[:, :-1], seg[:, -1:]], dim=1) * 0.5
            hinge = (hard * w).sum(dim=1)
            worst = hard.amax(dim=1)
            clear = (soft * w).sum(dim=1)
        return {"length": length.numpy(), "smooth": smooth.numpy(), "hinge": hinge.numpy(), "worst": worst.numpy(),
                "clearance": clear.numpy()}

    def cost(self, x: np.ndarray) -> np.ndarray:
        t = self.terms(x)
        c = self.cfg
        return (c.w_collision * t["hinge"] + c.w_worst * t["worst"] + c.w_clearance * t["clearance"]
                + c.w_length * t["length"]
                + c.w_smooth * t["smooth"]).astype(np.float64)

