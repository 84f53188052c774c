"""Polish (ARCHITECTURE.md §5, step 1): a few batched Adam steps on the free control points of the
fitted quintic against a collision hinge on a dense evaluation, a position-limit hinge and a
small squared-jerk term. The first and last three control points stay fixed, so the endpoint
position, velocity and acceleration stay exact."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from .distance_grid import ClearanceField
from .scenes import ObstacleTensors
from .splines import QuinticFit

if TYPE_CHECKING:  # models.budget imports this module
    from .budget import Deadline

FIXED = 3  # control points at each end that pin position, velocity and acceleration


@dataclass(frozen=True)
class PolishConfig:
    iterations: int  # a request's comes from the model card's recommendation (models.card)
    learning_rate: float = 0.01
    dense: int = 128
    margin: float = 0.02
    jerk_weight: float = 0.05
    early_stop: bool = True
    # one margin per trajectory instead of `margin` (the fallback polishes each path towards
    # several clearance goals in one batch: a step costs the arm about as much for 2 rows as for 1)
    row_margins: tuple[float, ...] | None = None


def collision_hinge(points: torch.Tensor, obstacles: ObstacleTensors | ClearanceField, radius: float,
                    margin: float) -> torch.Tensor:
    """Sum over points of relu(margin - clearance), per trajectory: points (N, L, d) -> (N,)."""
    if not obstacles.count:
        return points.new_zeros(points.shape[0])
    return torch.relu(margin - (obstacles.distance(points) - radius)).sum(dim=1)


def polish(control: torch.Tensor, fit: QuinticFit, obstacles: ObstacleTensors | ClearanceField, radius: float,
           lower: torch.Tensor, upper: torch.Tensor, config: PolishConfig,
           deadline: Deadline | None = None) -> torch.Tensor:
    """Return polished control points (N, n_ctrl, d). A trajectory stops being polished once
    none of its points is inside the margin and all are inside the limits (the jerk term
    alone is not worth the time: the smoothing pass after the polish, models.smooth, is
    cheaper), so each step costs only what is still in collision.

    The loss  sum_n [ hinge(clearance) + 10 * limit excess + jerk_weight * jerk / jerk_ref ]
    has an analytic gradient (the signed distance's unit direction where the hinge is
    active, the limit signs, the jerk's quadratic form), applied through the basis matrices
    and a batched Adam step written out (per-trajectory state, so the active set can shrink):
    no autograd graph per step, which cost as much as everything else together. The step works
    in place on the active rows, kept compacted, with the fixed ends' share of the points and of
    the jerk gradient computed once: 1.2-1.8x faster than indexing the whole batch's state at
    every step, for small tensors' per-operation cost is most of a step. `deadline` is checked
    before every step (models.budget)."""
    if config.row_margins is not None and len(config.row_margins) != control.shape[0]:
        raise ValueError(f"{len(config.row_margins)} row margins for {control.shape[0]} trajectories")
    if config.iterations <= 0 or control.shape[1] <= 2 * FIXED:
        return control
    free = control[:, FIXED:-FIXED].detach().clone()
    b0 = fit.basis(config.dense, 0, control)
    b3 = fit.basis(config.dense, 3, control)
    b0_free = b0[:, FIXED:-FIXED]
    n_jerk = b3.shape[0] * control.shape[-1]
    jerk_ref = torch.einsum("lc,ncd->nld", b3, control).pow(2).mean(dim=(1, 2)).clamp(min=1e-9)
    jerk_scale = (2.0 * config.jerk_weight / n_jerk / jerk_ref)[:, None, None]
    # the jerk term's gradient in the free points, b3_free^T b3 ctrl, as one operator on the free
    # points and a constant per trajectory from its fixed ends
    jerk_free = b3[:, FIXED:-FIXED].T @ b3                                   # (n_free, n_ctrl)
    ends = control.detach().clone()
    ends[:, FIXED:-FIXED] = 0.0
    fixed_points = torch.einsum("lc,ncd->nld", b0, ends)                     # the ends' share of each point
    fixed_jerk = torch.einsum("fc,ncd->nfd", jerk_free, ends) * jerk_scale
    jerk_free = jerk_free[:, FIXED:-FIXED]
    # Adam (torch.optim.Adam's defaults). A trajectory leaves the active set for good, so every
    # active one has taken as many steps as the loop: the bias corrections are the loop's. The
    # active rows' state is kept compacted, and a leaving row's points written back once.
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    margin = (torch.as_tensor(config.row_margins, dtype=control.dtype)[:, None] if config.row_margins is not None
              else torch.full((control.shape[0], 1), config.margin, dtype=control.dtype))
    active = torch.arange(free.shape[0])
    x = free.clone()
    m, v = torch.zeros_like(x), torch.zeros_like(x)
    scale = jerk_scale
    for step in range(1, config.iterations + 1):
        if not len(active):
            break
        if deadline is not None:
            deadline.check()
        points = torch.einsum("lc,ncd->nld", b0_free, x).add_(fixed_points)
        outside = (points - points.clamp(lower, upper)).sign_()
        if obstacles.count:
            sdf, direction = obstacles.distance_with_gradient(points)
            hinge = (sdf - radius) < margin                                 # (n, L): clearance inside the margin
            d_points = direction.mul_(-hinge[..., None].to(points.dtype))
            busy = hinge.any(dim=1)
        else:
            d_points = torch.zeros_like(points)
            busy = torch.zeros(len(active), dtype=torch.bool)
        busy |= outside.ne(0).any(dim=2).any(dim=1)
        if config.early_stop and not bool(busy.all()):
            if not bool(busy.any()):
                break
            keep = busy.nonzero().squeeze(1)
            free[active] = x                                               # the leaving rows' final points
            active, x, m, v = active[keep], x[keep], m[keep], v[keep]
            d_points, outside = d_points[keep], outside[keep]
            fixed_points, fixed_jerk, scale, margin = fixed_points[keep], fixed_jerk[keep], scale[keep], margin[keep]
        d_points.add_(outside, alpha=10.0)
        grad = torch.einsum("lc,nld->ncd", b0_free, d_points)
        grad += torch.einsum("fc,ncd->nfd", jerk_free, x).mul_(scale).add_(fixed_jerk)
        m.mul_(beta1).add_(grad, alpha=1 - beta1)
        v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        denominator = (v.sqrt() / math.sqrt(1 - beta2 ** step)).add_(eps)
        x = x.addcdiv(m, denominator, value=-config.learning_rate / (1 - beta1 ** step))
    free[active] = x
    return torch.cat([control[:, :FIXED].detach(), free, control[:, -FIXED:].detach()], dim=1)
