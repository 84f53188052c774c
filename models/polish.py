"""Polish (ARCHITECTURE.md §5, step 1): a few batched Adam steps on the free control points of the
fitted quintic against a collision hinge on a dense evaluation, a position-limit hinge and a
small squared-jerk term. The first and last three control points stay fixed, so the endpoint
position, velocity and acceleration stay exact."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .scenes import ObstacleTensors, signed_distance, signed_distance_with_gradient
from .splines import QuinticFit

FIXED = 3  # control points at each end that pin position, velocity and acceleration


@dataclass(frozen=True)
class PolishConfig:
    iterations: int  # a request's comes from the model card's recommendation (models.card)
    learning_rate: float = 0.01
    dense: int = 128
    margin: float = 0.02
    jerk_weight: float = 0.05
    early_stop: bool = True


def collision_hinge(points: torch.Tensor, obstacles: ObstacleTensors, radius: float, margin: float) -> torch.Tensor:
    """Sum over points of relu(margin - clearance), per trajectory: points (N, L, d) -> (N,)."""
    if not obstacles.count:
        return points.new_zeros(points.shape[0])
    return torch.relu(margin - (signed_distance(points, obstacles) - radius)).sum(dim=1)


def polish(control: torch.Tensor, fit: QuinticFit, obstacles: ObstacleTensors, radius: float,
           lower: torch.Tensor, upper: torch.Tensor, config: PolishConfig) -> torch.Tensor:
    """Return polished control points (N, n_ctrl, d). Stops early once no sample has any
    point inside the margin (the jerk term alone is not worth the time).

    The loss  sum_n [ hinge(clearance) + 10 * limit excess + jerk_weight * jerk / jerk_ref ]
    has an analytic gradient (the signed distance's unit direction where the hinge is
    active, the limit signs, the jerk's quadratic form), applied through the basis matrices:
    no autograd graph per step, which cost as much as everything else together."""
    if config.iterations <= 0 or control.shape[1] <= 2 * FIXED:
        return control
    head, tail = control[:, :FIXED].detach(), control[:, -FIXED:].detach()
    free = control[:, FIXED:-FIXED].detach().clone()
    optimiser = torch.optim.Adam([free], lr=config.learning_rate)
    b0 = fit.basis(config.dense, 0, control)
    b3 = fit.basis(config.dense, 3, control)
    b0_free, b3_free = b0[:, FIXED:-FIXED], b3[:, FIXED:-FIXED]
    n_jerk = b3.shape[0] * control.shape[-1]
    jerk_ref = torch.einsum("lc,ncd->nld", b3, control).pow(2).mean(dim=(1, 2)).clamp(min=1e-9)
    jerk_scale = (2.0 * config.jerk_weight / n_jerk / jerk_ref)[:, None, None]
    for _ in range(config.iterations):
        ctrl = torch.cat([head, free, tail], dim=1)
        points = torch.einsum("lc,ncd->nld", b0, ctrl)
        if obstacles.count:
            sdf, direction = signed_distance_with_gradient(points, obstacles)
            active = (config.margin - (sdf - radius)) > 0  # (N, L)
            if config.early_stop and not bool(active.any()):
                break
            d_points = -direction * active[..., None].to(points.dtype)
        elif config.early_stop:
            break
        else:
            d_points = torch.zeros_like(points)
        d_points = d_points + 10.0 * ((points > upper).to(points.dtype) - (points < lower).to(points.dtype))
        jerk = torch.einsum("lc,ncd->nld", b3, ctrl)
        free.grad = torch.einsum("lc,nld->ncd", b0_free, d_points) + torch.einsum("lc,nld->ncd", b3_free, jerk) * jerk_scale
        optimiser.step()
    return torch.cat([head, free, tail], dim=1)
