"""Solvers and the path interface (DESIGN 2.3, 2.4)."""
import math

import pytest
import torch

from models.field.path import LinearPath, get_path
from models.requests import Solver
from models.sampler import EVALUATIONS_PER_STEP, integrate


def test_linear_path_target_is_time_derivative_of_interpolant():
    path = get_path("linear")
    g = torch.Generator().manual_seed(0)
    noise, data = torch.randn(4, 6, 64, generator=g, dtype=torch.float64), torch.randn(4, 6, 64, generator=g, dtype=torch.float64)
    t = torch.rand(4, generator=g, dtype=torch.float64) * 0.98 + 0.01
    h = 1e-6
    fd = (path.interpolant(noise, data, t + h) - path.interpolant(noise, data, t - h)) / (2 * h)
    assert torch.allclose(fd, path.sample(noise, data, t).target, atol=1e-8)


@pytest.mark.parametrize("solver", list(Solver))
def test_every_solver_follows_the_straight_flow_exactly(solver):
    # The conditional field of the linear path is constant along its straight line.
    noise, data = torch.randn(3, 6, 16, dtype=torch.float64), torch.randn(3, 6, 16, dtype=torch.float64)
    x1 = integrate(lambda x, t: data - noise, noise, steps=7, solver=solver)
    assert torch.allclose(x1, data, atol=1e-12)


def test_rk4_integrates_a_time_polynomial_field_exactly():
    # dx/dt = 1 + 2t + 3t^2 + 4t^3  =>  x(1) = x0 + 4; RK4 is exact for cubics in t.
    x0 = torch.zeros(2, 3, dtype=torch.float64)
    x1 = integrate(lambda x, t: torch.full_like(x, 1 + 2 * t + 3 * t**2 + 4 * t**3), x0, steps=3, solver=Solver.RK4)
    assert torch.allclose(x1, x0 + 4.0, atol=1e-12)


def test_rk4_is_fourth_order_on_a_linear_field():
    x0 = torch.ones(1, dtype=torch.float64)
    errors = [abs(integrate(lambda x, t: -x, x0, n, Solver.RK4).item() - math.exp(-1)) for n in (4, 8)]
    assert 12 < errors[0] / errors[1] < 20  # ~2^4


def test_projection_runs_after_every_step_and_counts():
    calls = []
    integrate(lambda x, t: x, torch.zeros(1), 5, Solver.MIDPOINT, project=lambda x, t: calls.append(t) or x)
    assert calls == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])
    assert EVALUATIONS_PER_STEP[Solver.RK4] == 4
