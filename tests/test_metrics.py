"""The benchmark's quality measures (models/metrics.py) on cases with known answers."""
import numpy as np
import pytest

from flowmp.models.metrics import (homotopy_classes, integration_error, mean_squared_jerk, path_length, smoothness,
                            waypoint_variance, winding_numbers)
from flowmp.models.splines import QuinticFit


def test_integration_error_vanishes_for_a_consistent_spline_and_measures_a_scaled_velocity():
    rng = np.random.default_rng(0)
    fit = QuinticFit.build(64)
    import torch

    u = np.linspace(0.0, 1.0, fit.n_ctrl)[None, :, None]
    bend = rng.normal(0.0, 0.3, size=(3, 1, 2)) * np.sin(np.pi * u) + rng.normal(0.0, 0.1, size=(3, 1, 2)) * np.sin(3 * np.pi * u)
    control = torch.as_tensor(-0.8 + 1.6 * u * np.array([1.0, -0.5]) + bend)  # a planner-like bent line
    control[:, :3], control[:, -3:] = control[:, :1], control[:, -1:]  # rest to rest, as every plan
    q, qd = (x.numpy() for x in fit.evaluate(control, 257, (0, 1)))
    s = np.linspace(0.0, 1.0, 257)
    assert integration_error(s, q, qd).max() < 1e-5  # the quadrature floor at 257 samples
    err = integration_error(s, q, 1.1 * qd)
    assert np.allclose(err, 0.1 * np.abs(q[:, -1] - q[:, 0]), atol=1e-5)


def test_smoothness_and_jerk_of_known_curves():
    t = np.linspace(0.0, 2.0, 401)[None]
    straight = np.stack([t[0], 0 * t[0]], axis=-1)[None]  # constant unit velocity
    assert smoothness(np.ones_like(straight)) == pytest.approx([0.0])
    assert path_length(straight) == pytest.approx([2.0])
    qdd = np.stack([3 * t[0] ** 2, 0 * t[0]], axis=-1)[None]  # jerk 6 t: (1/T) int 36 t^2 = 12 T^2
    assert mean_squared_jerk(t, qdd) == pytest.approx([48.0], rel=1e-3)
    v = np.stack([np.sin(np.pi * t[0]), 0 * t[0]], axis=-1)[None]  # total variation of sin over 2 periods' half-waves
    assert smoothness(v) == pytest.approx([4.0], rel=1e-3)


def test_winding_numbers_and_homotopy_classes_tell_the_sides_of_an_obstacle():
    s = np.linspace(0.0, 1.0, 50)
    above = np.stack([2 * s - 1, np.sin(np.pi * s)], axis=-1)
    below = above * np.array([1.0, -1.0])
    straight_ish = np.stack([2 * s - 1, 0.01 * np.sin(np.pi * s)], axis=-1)
    centre = np.array([[0.0, 0.3]])
    w = winding_numbers(np.stack([above, below]), centre)
    assert abs(w[0, 0]) == 1 and w[1, 0] == 0
    assert homotopy_classes(np.stack([above, below, below]), centre) == 2
    assert homotopy_classes(np.stack([below, straight_ish]), centre) == 1
    assert waypoint_variance(above[None]) == 0.0 and waypoint_variance(np.stack([above, below])) > 0.1
