"""Polish (DESIGN 2.5 item 1): a few batched Adam steps on the free control points of the
fitted quintic against a collision hinge on a dense evaluation, a position-limit hinge and a
small squared-jerk term. The first and last three control points stay fixed, so the endpoint
position, velocity and acceleration stay exact."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .scenes import ObstacleTensors, signed_distance
from .splines import QuinticFit

FIXED = 3  # control points at each end that pin position, velocity and acceleration


@dataclass(frozen=True)
class PolishConfig:
    iterations: int = 30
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
    point inside the margin (the jerk term alone is not worth the time)."""
    if config.iterations <= 0 or control.shape[1] <= 2 * FIXED:
        return control
    head, tail = control[:, :FIXED].detach(), control[:, -FIXED:].detach()
    free = control[:, FIXED:-FIXED].detach().clone().requires_grad_(True)
    optimiser = torch.optim.Adam([free], lr=config.learning_rate)
    b0 = fit.basis(config.dense, 0, control)
    b3 = fit.basis(config.dense, 3, control)
    with torch.no_grad():
        jerk_ref = torch.einsum("lc,ncd->nld", b3, control).pow(2).mean(dim=(1, 2)).clamp(min=1e-9)
    with torch.enable_grad():
        for _ in range(config.iterations):
            ctrl = torch.cat([head, free, tail], dim=1)
            points = torch.einsum("lc,ncd->nld", b0, ctrl)
            collision = collision_hinge(points, obstacles, radius, config.margin)
            if config.early_stop and not bool((collision > 0).any()):
                break
            limits = (torch.relu(points - upper) + torch.relu(lower - points)).sum(dim=(1, 2))
            jerk = torch.einsum("lc,ncd->nld", b3, ctrl).pow(2).mean(dim=(1, 2)) / jerk_ref
            loss = (collision + 10.0 * limits + config.jerk_weight * jerk).sum()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
    return torch.cat([head, free.detach(), tail], dim=1)
