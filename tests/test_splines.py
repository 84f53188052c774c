"""The final-trajectory fit and time scaling (ARCHITECTURE.md §1, §5)."""
import numpy as np
import pytest
import torch

from flowmp.models.splines import QuinticFit, fixed_rate_steps, minimum_duration, via_point_operators


def _random_rest_to_rest(n: int, d: int, seed: int = 0, length: int = 64):
    rng = np.random.default_rng(seed)
    via = rng.uniform(-0.8, 0.8, size=(n, 8 + 2, d))
    d0, d1, d2 = via_point_operators(8, length)
    to_t = lambda a: torch.as_tensor(np.einsum("lk,nkd->nld", a, via))
    return to_t(d0), to_t(d1), to_t(d2)


def test_fit_reproduces_a_quintic_and_keeps_endpoint_states():
    fit = QuinticFit.build(64, 32)
    q, qd, qdd = _random_rest_to_rest(5, 2)
    control = fit.fit(q, qd, qdd)
    s, s1, s2 = fit.evaluate(control, 64)
    # the fit hits the endpoint states exactly (equality constraints)
    assert torch.allclose(s[:, 0], q[:, 0], atol=1e-10) and torch.allclose(s[:, -1], q[:, -1], atol=1e-10)
    assert s1[:, [0, -1]].abs().max() < 1e-9 and s2[:, [0, -1]].abs().max() < 1e-7
    # and follows the sampled curve closely (the expert spline is smooth)
    assert (s - q).abs().max() < 0.05


def test_channels_agree_to_round_off_at_any_length():
    from scipy.interpolate import BSpline

    fit = QuinticFit.build(64, 24)
    q, qd, qdd = _random_rest_to_rest(3, 3, seed=1)
    control = fit.fit(q, qd, qdd)
    for length in (8, 64, 257):
        s, s1, s2, s3 = (c.numpy() for c in fit.evaluate(control, length, (0, 1, 2, 3)))
        phase = np.linspace(0.0, 1.0, length)
        phase[-1] = np.nextafter(1.0, 0.0)
        for i in range(control.shape[0]):
            spline = BSpline(np.asarray(fit.knots), control[i].numpy(), 5)
            # every channel is the exact derivative of the one before it
            for k, channel in enumerate((s, s1, s2, s3)):
                exact = spline.derivative(k)(phase) if k else spline(phase)
                assert np.abs(channel[i] - exact).max() <= 1e-9 * max(1.0, np.abs(exact).max())
    # and their physical versions integrate to each other: int qd dt = q(T) - q(0)
    from scipy.integrate import romb
    T = 2.5
    s, s1 = (c.numpy() for c in fit.evaluate(control, 2**12 + 1, (0, 1)))
    displacement = romb(s1 / T, dx=T / 2**12, axis=1)
    assert np.abs(displacement - (s[:, -1] - s[:, 0])).max() < 1e-6


def test_fit_operator_rejects_impossible_sizes():
    with pytest.raises(ValueError):
        QuinticFit.build(16, 40)


def test_minimum_duration_meets_the_tightest_limit():
    fit = QuinticFit.build(64, 32)
    control = fit.fit(*_random_rest_to_rest(4, 2, seed=2))
    d1, d2, d3 = fit.evaluate(control, 2048, (1, 2, 3))
    v, a, j = torch.tensor([1.0, 1.0]), torch.tensor([2.0, 2.0]), torch.tensor([10.0, 10.0])
    T = minimum_duration(d1, d2, d3, v, a, j)
    ratios = torch.stack([
        (d1.abs() / T[:, None, None] / v).amax(dim=(1, 2)),
        (d2.abs() / T[:, None, None] ** 2 / a).amax(dim=(1, 2)),
        (d3.abs() / T[:, None, None] ** 3 / j).amax(dim=(1, 2)),
    ])
    assert torch.allclose(ratios.amax(dim=0), torch.ones(4, dtype=ratios.dtype), atol=1e-9)
    assert (ratios <= 1 + 1e-9).all()


def _via_point_controls(n=40, seed=5):
    rng = np.random.default_rng(seed)
    start, goal = np.array([-0.8, -0.6]), np.array([0.7, 0.8])
    vias = rng.uniform(-0.6, 0.6, size=(n, 3, 2))  # stays inside [-1, 1]
    nodes = np.concatenate([np.broadcast_to(start, (n, 1, 2)), vias, np.broadcast_to(goal, (n, 1, 2))], axis=1)
    channels = [torch.as_tensor(np.einsum("lk,nkd->nld", op, nodes)) for op in via_point_operators(3, 64)]
    fit = QuinticFit.build(64, 32)
    return fit, fit.fit(*channels)


def test_derivative_bounds_are_sound_and_tight():
    """The refined control polygon bounds |S^(k)| from above everywhere (also for rough
    control polygons, where it is loosest), and is within 1% of the peaks of smooth curves."""
    fit = QuinticFit.build(64, 32)
    rough = torch.cumsum(torch.randn(60, 32, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.1,
                         dim=1)
    _, smooth = _via_point_controls()
    for control, slack in ((rough, 1.02), (smooth, 1.01)):
        bounds = fit.derivative_bounds(control, (1, 2, 3))
        peaks = [d.abs().amax(dim=1) for d in fit.evaluate(control, 20001, (1, 2, 3))]
        for bound, peak in zip(bounds, peaks):
            assert bound.shape == peak.shape
            assert torch.all(bound >= peak * (1 - 1e-12))
            assert torch.all(bound <= peak * slack + 1e-12)


def test_fixed_rate_evaluation_is_the_uniform_one_per_trajectory():
    """evaluate_steps: row i at phases j / steps[i] is `evaluate` at steps[i] + 1 points, then at rest at its goal."""
    fit = QuinticFit.build(64, 32)
    control = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (3, 32, 2)))
    steps = np.array([10, 37, 10])
    padded = fit.evaluate_steps(control, steps, (0, 1, 2, 3))
    assert all(p.shape == (3, 38, 2) for p in padded)
    for i, m in enumerate(steps.tolist()):
        own = fit.evaluate(control[i:i + 1], m + 1, (0, 1, 2, 3))
        for k, (p, o) in enumerate(zip(padded, own)):
            torch.testing.assert_close(p[i, :m + 1], o[0], rtol=0, atol=1e-12)
            rest = p[i, m + 1:]
            assert torch.equal(rest, control[i, -1].expand_as(rest)) if k == 0 else not rest.any()


def test_fixed_rate_steps_round_durations_up_to_whole_steps():
    durations = torch.tensor([1.0, 1.0 + 1e-13, 1.001, 1e-4], dtype=torch.float64)
    assert fixed_rate_steps(durations, 0.01).tolist() == [100, 100, 101, 1]
