"""Retiming along the path (models.retime): the TOPP profile agrees with toppra, the retimed
trajectories are within every limit (Ruckig), never slower than uniform timing, and close to
time-optimal on a straight line."""
import numpy as np
import pytest
import torch

from flowmp.bench.motion_quality import toppra_duration

from flowmp.models.finish import certified_duration, fit_for_horizon, time_trajectories
from flowmp.models.limits import check_limits
from flowmp.models.resolve import DynamicLimits
from flowmp.models.retime import RetimeConfig, optimal_profile, profile_times, retime_controls, ArcLengthPath

LIMITS = DynamicLimits(np.ones(2), 2.0 * np.ones(2), 10.0 * np.ones(2))
FIT = fit_for_horizon(64)


def curved_polygons(n: int = 8, seed: int = 0) -> torch.Tensor:
    """Rest-to-rest polygons along gently bent arcs (what the polish hands over)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, 26)[None, :, None]
    start, goal = rng.uniform(-0.9, -0.4, (n, 1, 2)), rng.uniform(0.4, 0.9, (n, 1, 2))
    normal = np.stack([-(goal - start)[..., 1], (goal - start)[..., 0]], -1)
    bend = rng.uniform(-0.4, 0.4, (n, 1, 1)) * np.sin(np.pi * s) + rng.uniform(-0.1, 0.1, (n, 1, 1)) * np.sin(3 * np.pi * s)
    free = start + s * (goal - start) + bend * normal
    return torch.from_numpy(np.concatenate([np.repeat(start, 3, 1), free, np.repeat(goal, 3, 1)], axis=1))


def test_profile_matches_toppra():
    control = curved_polygons()
    path = ArcLengthPath(FIT.evaluate(control, 513, (0,))[0].numpy())
    d1, d2 = path.derivatives(129)
    ours = profile_times(optimal_profile(d1, d2, LIMITS.velocity, LIMITS.acceleration))[:, -1]
    theirs = np.array([toppra_duration(q, LIMITS) for q in FIT.evaluate(control, 257, (0,))[0].numpy()])
    assert np.all(np.isfinite(ours)) and len(ours) == 8
    np.testing.assert_allclose(ours, theirs, rtol=0.05)


def test_retimed_is_within_limits_and_never_slower():
    control = curved_polygons(seed=1)
    duration_of = lambda c: certified_duration(FIT, c, LIMITS)
    retimed = retime_controls(FIT, control, LIMITS, duration_of)
    before, after = duration_of(control), duration_of(retimed)
    assert torch.all(after <= before + 1e-12) and torch.any(after < 0.9 * before)
    # start and goal states are untouched: rest at both ends, same positions
    assert torch.equal(retimed[:, :3], control[:, :3]) and torch.equal(retimed[:, -3:], control[:, -3:])
    timed = time_trajectories(FIT, retimed, 64, LIMITS, None)
    assert bool(timed.certified.all())
    dt = (timed.duration / 63).numpy()
    report = check_limits(timed.q.numpy(), timed.qd.numpy(), timed.qdd.numpy(), dt, LIMITS.velocity,
                          LIMITS.acceleration, LIMITS.jerk)  # every segment through Ruckig
    assert report.within_limits.all()


def test_straight_line_is_close_to_time_optimal():
    s = np.linspace(0.0, 1.0, 26)[:, None]
    line = np.concatenate([np.zeros((3, 2)), s * [1.45, 0.0], np.tile([1.45, 0.0], (3, 1))])[None]
    control = torch.from_numpy(line)
    retimed = retime_controls(FIT, control, LIMITS, lambda c: certified_duration(FIT, c, LIMITS))
    # velocity/acceleration-optimal: 1.95 s; the jerk limit alone adds a_max / j_max = 0.2 s
    duration = float(certified_duration(FIT, retimed, LIMITS)[0])
    assert duration < 1.3 * 1.95 < float(certified_duration(FIT, control, LIMITS)[0])


@pytest.mark.parametrize("limits", [
    DynamicLimits(np.array([1e-300, 1e300]), np.array([1e300, 1e300]), np.array([1e-300, 1.0])),
    DynamicLimits(np.ones(2), np.ones(2), np.ones(2) * 1e-6),
])
def test_extreme_limits_keep_uniform_timing(limits):
    control = curved_polygons(n=3, seed=2)
    retimed = retime_controls(FIT, control, limits, lambda c: certified_duration(FIT, c, limits))
    assert retimed.shape == control.shape and bool(torch.isfinite(retimed).all())


def test_disabled_returns_the_polygons():
    control = curved_polygons(n=2)
    out = retime_controls(FIT, control, LIMITS, lambda c: certified_duration(FIT, c, LIMITS), RetimeConfig(enabled=False))
    assert torch.equal(out, control.double())
