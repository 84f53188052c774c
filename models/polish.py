"""Polish (ARCHITECTURE.md §5, step 1): a few batched Adam steps on the free control points of the
fitted quintic against a collision hinge on a dense evaluation, a position-limit hinge and a
small squared-jerk term. The first and last three control points stay fixed, so the endpoint
position, velocity and acceleration stay exact."""
from __future__ import annotations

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
    no autograd graph per step, which cost as much as everything else together. `deadline`
    is checked before every step (models.budget)."""
    if config.iterations <= 0 or control.shape[1] <= 2 * FIXED:
        return control
    head, tail = control[:, :FIXED].detach(), control[:, -FIXED:].detach()
    free = control[:, FIXED:-FIXED].detach().clone()
    b0 = fit.basis(config.dense, 0, control)
    b3 = fit.basis(config.dense, 3, control)
    b0_free, b3_free = b0[:, FIXED:-FIXED], b3[:, FIXED:-FIXED]
    n_jerk = b3.shape[0] * control.shape[-1]
    jerk_ref = torch.einsum("lc,ncd->nld", b3, control).pow(2).mean(dim=(1, 2)).clamp(min=1e-9)
    jerk_scale = (2.0 * config.jerk_weight / n_jerk / jerk_ref)[:, None, None]
    # Adam (torch.optim.Adam's defaults) on every trajectory's own moments and step count
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    m, v = torch.zeros_like(free), torch.zeros_like(free)
    steps = torch.zeros(free.shape[0], dtype=free.dtype)
    active = torch.arange(free.shape[0])
    for _ in range(config.iterations):
        if not len(active):
            break
        if deadline is not None:
            deadline.check()
        ctrl = torch.cat([head[active], free[active], tail[active]], dim=1)
        points = torch.einsum("lc,ncd->nld", b0, ctrl)
        outside = (points > upper).to(points.dtype) - (points < lower).to(points.dtype)
        if obstacles.count:
            sdf, direction = obstacles.distance_with_gradient(points)
            clearance = sdf - radius
            hinge = (config.margin - clearance) > 0  # (n, L)
            d_points = -direction * hinge[..., None].to(points.dtype)
            busy = hinge.any(dim=1) | outside.abs().amax(dim=(1, 2)).bool()
        else:
            d_points = torch.zeros_like(points)
            busy = outside.abs().amax(dim=(1, 2)).bool()
        if config.early_stop:
            if not bool(busy.any()):
                break
            keep = busy.nonzero().squeeze(1)
            active, points, d_points, outside = active[keep], points[keep], d_points[keep], outside[keep]
            ctrl = ctrl[keep]
        d_points = d_points + 10.0 * outside
        jerk = torch.einsum("lc,ncd->nld", b3, ctrl)
        grad = (torch.einsum("lc,nld->ncd", b0_free, d_points)
                + torch.einsum("lc,nld->ncd", b3_free, jerk) * jerk_scale[active])
        steps[active] += 1
        m[active] = beta1 * m[active] + (1 - beta1) * grad
        v[active] = beta2 * v[active] + (1 - beta2) * grad.square()
        t = steps[active][:, None, None]
        m_hat = m[active] / (1 - beta1 ** t)
        v_hat = v[active] / (1 - beta2 ** t)
        free[active] -= config.learning_rate * m_hat / (v_hat.sqrt() + eps)
    return torch.cat([head, free, tail], dim=1)
