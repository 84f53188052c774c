"""Solvers and the path interface (ARCHITECTURE.md §3, §4)."""
import math

import pytest
import torch

from flowmp.models.field.path import get_path
from flowmp.models.requests import Solver
from flowmp.models.sampler import EVALUATIONS_PER_STEP, integrate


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
    x1 = integrate(lambda x, t: data - noise, noise, steps=7, solver=solver).final
    assert torch.allclose(x1, data, atol=1e-12)


def test_rk4_integrates_a_time_polynomial_field_exactly():
    # dx/dt = 1 + 2t + 3t^2 + 4t^3  =>  x(1) = x0 + 4; RK4 is exact for cubics in t.
    x0 = torch.zeros(2, 3, dtype=torch.float64)
    x1 = integrate(lambda x, t: torch.full_like(x, 1 + 2 * t + 3 * t**2 + 4 * t**3), x0, steps=3, solver=Solver.RK4).final
    assert torch.allclose(x1, x0 + 4.0, atol=1e-12)


def test_rk4_is_fourth_order_on_a_linear_field():
    x0 = torch.ones(1, dtype=torch.float64)
    errors = [abs(integrate(lambda x, t: -x, x0, n, Solver.RK4).final.item() - math.exp(-1)) for n in (4, 8)]
    assert 12 < errors[0] / errors[1] < 20  # ~2^4


def test_projection_runs_after_every_step_and_counts():
    calls = []
    integrate(lambda x, t: x, torch.zeros(1), 5, Solver.MIDPOINT, project=lambda x, t: calls.append(t) or x)
    assert calls == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])
    assert EVALUATIONS_PER_STEP[Solver.RK4] == 4


@pytest.mark.parametrize("name", ["linear", "quadratic", "cubic"])
def test_every_path_state_derivative_is_the_time_derivative_of_its_interpolant(name):
    # The flow-time ODE the sampler integrates (state derivative built from the target field)
    # reproduces the path: d/dt interpolant == state_derivative(interpolant, target).
    path = get_path(name)
    g = torch.Generator().manual_seed(1)
    noise, data = torch.randn(4, 6, 32, generator=g, dtype=torch.float64), torch.randn(4, 6, 32, generator=g, dtype=torch.float64)
    t = torch.rand(4, generator=g, dtype=torch.float64) * 0.98 + 0.01
    h = 1e-6
    fd = (path.interpolant(noise, data, t + h) - path.interpolant(noise, data, t - h)) / (2 * h)
    sample = path.sample(noise, data, t)
    assert sample.x_t.shape == (4, 6 + path.extra_channels(2), 32)
    derivative = torch.stack([path.state_derivative(sample.x_t[i:i + 1], sample.target[i:i + 1])[0] for i in range(4)])
    assert torch.allclose(fd, derivative, atol=1e-7)


@pytest.mark.parametrize("name", ["quadratic", "cubic"])
def test_higher_order_paths_start_at_the_noise_and_end_at_the_data(name):
    path = get_path(name)
    noise, data = torch.randn(2, 6, 16, dtype=torch.float64), torch.randn(2, 6, 16, dtype=torch.float64)
    zero, one = torch.zeros(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64)
    assert torch.allclose(path.interpolant(noise, data, zero), path.initial_state(noise))
    assert torch.allclose(path.interpolant(noise, data, one)[:, :6], data)
    # the paper's closed forms for the position channel
    t = torch.full((2,), 0.3, dtype=torch.float64)
    e, e1, e2, q1 = noise[:, :2], noise[:, 2:4], noise[:, 4:], data[:, :2]
    tt = 0.3
    expected = {"quadratic": (1 - tt**2) * e + (tt - tt**2) * e1 + tt**2 * q1,
                "cubic": (1 - tt**3) * e + (tt - tt**3) * e1 + (tt**2 - tt**3) / 2 * e2 + tt**3 * q1}[name]
    assert torch.allclose(path.interpolant(noise, data, t)[:, :2], expected)


@pytest.mark.parametrize("name,solver", [("linear", Solver.EULER), ("linear", Solver.MIDPOINT), ("linear", Solver.RK4),
                                         ("quadratic", Solver.MIDPOINT), ("quadratic", Solver.RK4), ("cubic", Solver.RK4)])
def test_integrating_the_conditional_field_of_each_path_reaches_the_data(name, solver):
    # The exact conditional field (the target for fixed noise and data) is constant in t, so
    # the state is a polynomial of degree `order` in t: a solver of at least that order
    # lands exactly on the data.
    path = get_path(name)
    noise, data = torch.randn(3, 6, 16, dtype=torch.float64), torch.randn(3, 6, 16, dtype=torch.float64)
    target = path.target(noise, data, torch.zeros(3, dtype=torch.float64))
    x1 = integrate(lambda x, t: path.state_derivative(x, target), path.initial_state(noise), 6, solver).final
    assert torch.allclose(x1[:, :6], data, atol=1e-10)


@pytest.mark.parametrize("name", ["linear", "quadratic", "cubic"])
def test_endpoint_estimate_is_exact_along_the_path(name):
    path = get_path(name)
    noise, data = torch.randn(2, 6, 16, dtype=torch.float64), torch.randn(2, 6, 16, dtype=torch.float64)
    t = 0.4
    x_t = path.interpolant(noise, data, torch.full((2,), t, dtype=torch.float64))
    assert torch.allclose(path.endpoint_estimate(x_t, path.target(noise, data, None), t), data, atol=1e-12)


def test_integrate_keeps_every_state_when_asked():
    x0 = torch.zeros(2, 3)
    trace = integrate(lambda x, t: torch.ones_like(x), x0, 4, Solver.EULER, keep_states=True)
    assert trace.times == (0.0, 0.25, 0.5, 0.75, 1.0)
    assert [float(s[0, 0]) for s in trace.states] == pytest.approx([0.0, 0.25, 0.5, 0.75, 1.0])
    assert trace.states[-1] is trace.final
    assert integrate(lambda x, t: torch.ones_like(x), x0, 4, Solver.EULER).states == ()


def test_the_one_sampling_path_keeps_positions_per_step_and_ends_at_its_channels(tiny_checkpoints):
    from flowmp.models.field.checkpoint import load_checkpoint
    from flowmp.models.sampler import GuidanceWeights, sample_flow
    from flowmp.models.scenes import load_scene

    model = load_checkpoint(next(tiny_checkpoints.glob("*.json")))
    scene = load_scene("simple2d")
    start, goal = torch.tensor([-0.8, -0.8]).numpy(), torch.tensor([0.8, 0.7]).numpy()
    flow = sample_flow(model, start, goal, 5, scene.tensors(), 0.01, GuidanceWeights(collision=1.0), 3,
                       Solver.MIDPOINT, torch.Generator().manual_seed(0), keep_states=True)
    assert flow.evaluations == 3 * EVALUATIONS_PER_STEP[Solver.MIDPOINT]
    assert [t for t, _ in flow.positions_by_time] == pytest.approx([0.0, 1 / 3, 2 / 3, 1.0])
    first, last = flow.positions_by_time[0][1], flow.positions_by_time[-1][1]
    assert first.shape == last.shape == (5, model.horizon, 2)
    assert torch.allclose(torch.as_tensor(last), flow.channels.q, atol=1e-6)
    assert not torch.allclose(torch.as_tensor(first), flow.channels.q, atol=1e-2)  # noise is not the answer
    again = sample_flow(model, start, goal, 5, scene.tensors(), 0.01, GuidanceWeights(collision=1.0), 3,
                        Solver.MIDPOINT, torch.Generator().manual_seed(0))
    assert torch.equal(again.channels.q, flow.channels.q) and again.positions_by_time == ()


def test_refining_a_given_path_from_a_late_flow_time_keeps_its_route(tiny_checkpoints):
    from flowmp.models.field.checkpoint import load_checkpoint
    from flowmp.models.requests import Channels
    from flowmp.models.sampler import GuidanceWeights, sample_flow
    from flowmp.models.scenes import empty_scene

    model = load_checkpoint(next(tiny_checkpoints.glob("*.json")))
    s = torch.linspace(0, 1, model.horizon, dtype=torch.float64)[None, :, None]
    start, goal = torch.tensor([-0.8, -0.8], dtype=torch.float64), torch.tensor([0.8, 0.7], dtype=torch.float64)
    bend = torch.tensor([0.5, -0.5], dtype=torch.float64) * torch.sin(torch.pi * s)  # a detour off the line
    path = Channels((start + s * (goal - start) + bend).expand(4, -1, -1).clone(),
                    torch.zeros(4, model.horizon, 2, dtype=torch.float64),
                    torch.zeros(4, model.horizon, 2, dtype=torch.float64))
    no_guidance = GuidanceWeights(collision=0.0)
    late = sample_flow(model, start.numpy(), goal.numpy(), 4, empty_scene(2).tensors(), 0.01, no_guidance, 2,
                       Solver.EULER, torch.Generator().manual_seed(0), refine=path, t_start=0.98)
    early = sample_flow(model, start.numpy(), goal.numpy(), 4, empty_scene(2).tensors(), 0.01, no_guidance, 2,
                        Solver.EULER, torch.Generator().manual_seed(0), refine=path, t_start=0.0)
    late_error = (late.channels.q - path.q).norm(dim=-1).max()
    early_error = (early.channels.q - path.q).norm(dim=-1).max()
    assert late_error < 0.15 < early_error
    assert torch.allclose(late.channels.q[:, 0], start.float().double(), atol=1e-6)


@pytest.mark.parametrize("solver,steps", [(Solver.EULER, 1), (Solver.EULER, 3), (Solver.MIDPOINT, 2),
                                          (Solver.RK4, 1), (Solver.RK4, 2)])
def test_evaluation_times_are_the_times_integrate_evaluates(solver, steps):
    from flowmp.models.sampler import evaluation_times

    seen = []
    integrate(lambda x, t: seen.append(t) or x, torch.zeros(1), steps, solver)
    assert list(evaluation_times(solver, steps)) == pytest.approx(seen)
    assert len(seen) == steps * EVALUATIONS_PER_STEP[solver]


def test_one_euler_step_is_guided_only_when_guidance_starts_at_zero(tiny_checkpoints):
    """sampler.guidance_start (calibration, resolve) moves guidance to t = 0 for one Euler step:
    from the default t = 0.25 it would never act there."""
    from flowmp.models.field.checkpoint import load_checkpoint
    from flowmp.models.sampler import GUIDANCE_START, GuidanceWeights, guidance_start, sample_flow
    from flowmp.models.scenes import load_scene

    assert guidance_start(Solver.EULER, 1) == 0.0 and guidance_start(Solver.EULER, 1, 0.0) == 0.0
    assert guidance_start(Solver.EULER, 2) == guidance_start(Solver.MIDPOINT, 1) == GUIDANCE_START == 0.25
    assert guidance_start(Solver.EULER, 4, 0.6) == 0.6 and guidance_start(Solver.EULER, 2, 0.6) == 0.0
    model = load_checkpoint(next(tiny_checkpoints.glob("*.json")))
    obstacles = load_scene("dense2d").tensors()
    start, goal = torch.tensor([-0.8, -0.8]).numpy(), torch.tensor([0.8, 0.7]).numpy()

    def q(weights):
        return sample_flow(model, start, goal, 6, obstacles, 0.01, weights, 1, Solver.EULER,
                           torch.Generator().manual_seed(0)).channels.q
    unguided = q(GuidanceWeights(collision=0.0))
    assert torch.equal(q(GuidanceWeights(collision=1.0, start_fraction=0.25)), unguided)
    assert not torch.allclose(q(GuidanceWeights(collision=1.0, start_fraction=0.0)), unguided, atol=1e-3)
