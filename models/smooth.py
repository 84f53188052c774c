"""Smoothing after the polish (ARCHITECTURE.md §5, step 1b): the polish buys clearance with
jerk (its hinge moves control points locally), so the free control points are then pulled
towards the jerk-minimising curve as far as the clearance allows.

For a smoothing strength mu the target is, in closed form,

    argmin_c  |B3 c|^2 + mu * u * sum_i w_i |c_i - c_polished,i|^2

over the free control points (the first and last three stay fixed, so the endpoint states
stay exact), B3 the phase jerk basis on a dense grid, u the mean diagonal of B3^T B3 and
w_i = 1, or `hold` for a control point whose section of the curve runs within `room` of an
obstacle: the curve straightens where it has room and keeps its polished shape where it
has not. One small batched linear solve per mu. Each trajectory keeps the strongest smoothing whose dense points stay at
least `keep` clear of every obstacle (or no closer than the polished curve was) and inside
the position limits; the weakest candidate is the polished curve itself. Coal then
verifies what is kept, as for every trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from .deadline import NO_DEADLINE, Deadline
from .distance_grid import ClearanceField
from .scenes import ObstacleTensors
from .splines import QuinticFit, basis_matrix

FIXED = 3
# curves per clearance call: the deadline is checked between them (against 556 obstacles a
# 256-curve batch was seconds in one call)
GUARD_CHUNK = 32

__all__ = ["ClearanceGuard", "ClearanceRequirement", "SmoothConfig", "smooth_controls"]


@dataclass(frozen=True)
class SmoothConfig:
    strengths: tuple[float, ...] = (1e-4, 1e-3, 1e-2, 1e-1)  # mu, strongest first
    keep: float = 0.01      # clearance (beyond the robot's radius) a smoothed curve must keep
    room: float = 0.05      # control points whose curve section is closer than this are held ...
    hold: float = 1e3       # ... this many times more firmly
    dense: int = 128
    enabled: bool = True


@lru_cache(maxsize=32)
def _jerk_operators(knots: tuple[float, ...], n_ctrl: int, dense: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Gram (F, F) of the free columns of the dense jerk basis, its coupling (F, 2 FIXED) to the
    fixed control points, and the mean diagonal of the Gram (the unit of the strengths)."""
    b3 = basis_matrix(knots, dense, 3)
    free_cols = np.arange(FIXED, n_ctrl - FIXED)
    fixed_cols = np.r_[np.arange(FIXED), np.arange(n_ctrl - FIXED, n_ctrl)]
    bf, bx = b3[:, free_cols], b3[:, fixed_cols]
    gram = bf.T @ bf
    return gram, bf.T @ bx, float(np.trace(gram) / len(free_cols))


@lru_cache(maxsize=32)
def _support(knots: tuple[float, ...], n_ctrl: int, dense: int) -> np.ndarray:
    """(F, dense) bool: the dense points each free control point moves."""
    return (basis_matrix(knots, dense, 0)[:, FIXED:n_ctrl - FIXED] > 1e-9).T


@dataclass(frozen=True)
class ClearanceRequirement:
    """What a replacement curve must keep: the worst clearance (N,), capped at `keep`, and
    whether the replaced curve stayed inside the position limits (N,)."""

    worst: torch.Tensor
    inside: torch.Tensor


@dataclass(frozen=True)
class ClearanceGuard:
    """The clearance of control polygons' curves on a dense grid, and the rule a replacement
    (smoothed here, retimed in models.retime) must pass: no closer to the obstacles than the
    curve it replaces or `keep`, whichever is less, and inside the limits where it was."""

    fit: QuinticFit
    obstacles: ObstacleTensors | ClearanceField
    radius: float
    lower: torch.Tensor
    upper: torch.Tensor
    keep: float = 0.01
    dense: int = 128
    deadline: Deadline = NO_DEADLINE  # checked per GUARD_CHUNK curves (models.budget)

    def measure(self, polygons: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Clearance per dense point (N, dense) and whether each curve is inside the limits (N,)."""
        points = torch.einsum("lc,ncd->nld", self.fit.basis(self.dense, 0, polygons.double()), polygons.double())
        if not self.obstacles.count:
            gap = torch.full(points.shape[:2], float("inf"), dtype=torch.float64)
        else:
            parts = []
            for part in points.split(GUARD_CHUNK):
                self.deadline.check()
                parts.append(self.obstacles.distance(part.float()).double() - self.radius)
            gap = torch.cat(parts) if parts else points.new_empty(points.shape[:2])
        inside = ((points >= self.lower.double()) & (points <= self.upper.double())).all(dim=(1, 2))
        return gap, inside

    def requirement(self, polygons: torch.Tensor,
                    measured: tuple[torch.Tensor, torch.Tensor] | None = None) -> ClearanceRequirement:
        """What a replacement of `polygons` must keep; `measured`: their `measure`, if at hand."""
        gap, inside = measured if measured is not None else self.measure(polygons)
        return ClearanceRequirement(torch.clamp(gap.amin(dim=1), max=self.keep), inside)

    def keeps(self, candidates: torch.Tensor, required: ClearanceRequirement) -> torch.Tensor:
        """(..., N, n_ctrl, d) candidates for the N curves of `required` -> (..., N) bool."""
        batch = candidates.shape[:-2]
        flat = candidates.reshape(-1, *candidates.shape[-2:])
        gap, inside = self.measure(flat)
        repeat = flat.shape[0] // required.worst.shape[0]
        ok = (gap.amin(dim=1) >= required.worst.repeat(repeat)) & (inside | ~required.inside.repeat(repeat))
        return ok.reshape(batch)


def smooth_controls(control: torch.Tensor, fit: QuinticFit, obstacles: ObstacleTensors | ClearanceField, radius: float,
                    lower: torch.Tensor, upper: torch.Tensor, config: SmoothConfig = SmoothConfig(),
                    deadline: Deadline = NO_DEADLINE,
                    measured: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Smoothed control polygons (N, n_ctrl, d), same dtype; see the module docstring. The
    deadline is checked per strength and per GUARD_CHUNK curves of each clearance call.
    `measured`: the polygons' ClearanceGuard.measure, when the caller has it."""
    if not config.enabled or control.shape[1] <= 2 * FIXED + 1:
        return control
    dtype = control.dtype
    c = control.double()
    guard = ClearanceGuard(fit, obstacles, radius, lower, upper, config.keep, config.dense, deadline)
    gram, coupling, unit = (torch.as_tensor(m, dtype=torch.float64) if isinstance(m, np.ndarray) else m
                            for m in _jerk_operators(fit.knots, fit.n_ctrl, config.dense))
    support = torch.as_tensor(_support(fit.knots, fit.n_ctrl, config.dense))
    measured = measured if measured is not None else guard.measure(c)
    gap = measured[0]
    required = guard.requirement(c, measured)
    # a control point whose curve section runs close to an obstacle is held near its polished
    # place; one with room is free to straighten the curve
    local = torch.where(support[None], gap[:, None, :], torch.full_like(gap[:, None, :], float("inf"))).amin(dim=2)
    tight = (local < config.room).to(torch.float64)                              # (N, F)
    fixed = torch.cat([c[:, :FIXED], c[:, -FIXED:]], dim=1)
    free = c[:, FIXED:-FIXED]
    rhs_fixed = -torch.einsum("fx,nxd->nfd", coupling, fixed)
    eye = torch.eye(gram.shape[0], dtype=torch.float64)
    chosen = c.clone()
    settled = torch.zeros(c.shape[0], dtype=torch.bool)
    for strength in config.strengths:
        deadline.check()
        weight = strength * unit * (1.0 + config.hold * tight)                  # (N, F)
        system = gram[None] + weight[:, :, None] * eye[None]
        candidate = c.clone()
        candidate[:, FIXED:-FIXED] = torch.linalg.solve(system, weight[:, :, None] * free + rhs_fixed)
        ok = ~settled & guard.keeps(candidate, required)
        chosen[ok] = candidate[ok]
        settled |= ok
        if bool(settled.all()):
            break
    return chosen.to(dtype)
