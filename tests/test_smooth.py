"""Smoothing after the polish (models.smooth): less jerk where there is room, clearance kept
where there is not, the endpoint states untouched."""
import numpy as np
import torch

from flowmp.models.finish import fit_for_horizon
from flowmp.models.scenes import ObstacleTensors, Sphere, signed_distance
from flowmp.models.smooth import SmoothConfig, smooth_controls

FIT = fit_for_horizon(64)
LOWER, UPPER = -torch.ones(2), torch.ones(2)
RADIUS = 0.005


def wiggly(n: int = 6, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, 26)[None, :, None]
    start, goal = np.array([[[-0.8, -0.6]]]), np.array([[[0.8, 0.6]]])
    free = start + s * (goal - start) + rng.normal(scale=0.03, size=(n, 26, 2))
    return torch.from_numpy(np.concatenate([np.repeat(start, n, 0).repeat(3, 1), free, np.repeat(goal, n, 0).repeat(3, 1)], 1))


def jerk_energy(control: torch.Tensor) -> torch.Tensor:
    return FIT.evaluate(control, 128, (3,))[0].pow(2).sum(dim=(1, 2))


def clearance(control: torch.Tensor, obstacles: ObstacleTensors) -> torch.Tensor:
    points = FIT.evaluate(control, 128, (0,))[0]
    return (signed_distance(points.float(), obstacles).double() - RADIUS).amin(dim=1)


def test_free_space_smoothing_cuts_jerk_and_keeps_the_ends():
    control = wiggly()
    none = ObstacleTensors.from_obstacles((), 2)
    smoothed = smooth_controls(control, FIT, none, RADIUS, LOWER, UPPER)
    assert torch.all(jerk_energy(smoothed) < 0.1 * jerk_energy(control))
    assert torch.equal(smoothed[:, :3], control[:, :3]) and torch.equal(smoothed[:, -3:], control[:, -3:])


def test_clearance_is_kept_near_obstacles():
    control = wiggly(seed=1)
    # an obstacle the straight line would cut, the wiggly curves pass beside it
    obstacles = ObstacleTensors.from_obstacles((Sphere((0.0, 0.12), 0.1),), 2)
    before = clearance(control, obstacles)
    config = SmoothConfig()
    smoothed = smooth_controls(control, FIT, obstacles, RADIUS, LOWER, UPPER, config)
    after = clearance(smoothed, obstacles)
    assert torch.all(after >= torch.clamp(before, max=config.keep) - 1e-9)
    assert torch.all(jerk_energy(smoothed) <= jerk_energy(control) + 1e-9)


def test_disabled_is_identity():
    control = wiggly(n=2)
    out = smooth_controls(control, FIT, ObstacleTensors.from_obstacles((), 2), RADIUS, LOWER, UPPER,
                          SmoothConfig(enabled=False))
    assert torch.equal(out, control)
