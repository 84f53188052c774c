"""Baselines behind the shared interface (issue 3): Stoch-GPMP, the MPD-style DDPM, the
bent-lines control, and run_sampler through the common fit -> polish -> verify stage."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from flowmp.models.baselines.diffusion import (DDPMPath, DDPMSchedule, DiffusionMode, DiffusionSampler, ddpm_card_fields,
                                        ddpm_loss, train_ddpm)
from flowmp.models.baselines.interface import BaselineQuery, BentLines, TrajectorySampler, UnsupportedQuery, run_sampler
from flowmp.models.baselines.stoch_gpmp import StochGPMP, gp_cost, gp_prior
from flowmp.models.field.checkpoint import CheckpointError, LoadedModel, Normalisation, load_checkpoint, save_checkpoint
from flowmp.models.field.network import NetworkConfig, TemporalUNet
from flowmp.models.field.training import TrainConfig, prepare_data
from flowmp.models.requests import Channels, StageTimings
from flowmp.models.polish import collision_hinge
from flowmp.models.robots import get_robot
from flowmp.models.scenes import ObstacleTensors, Sphere, signed_distance
from tests.conftest import tiny_card
from tests.test_training import tiny_expert_arrays

ROBOT = get_robot("point_mass_2d")
START, GOAL = np.array([-0.6, -0.05]), np.array([0.6, 0.05])
BLOCK = (Sphere((0.0, 0.0), 0.2),)  # on the straight start-goal line


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def query(batch=4, horizon=32, seed=0, obstacles=BLOCK) -> BaselineQuery:
    return BaselineQuery(ROBOT, START, GOAL, obstacles, batch=batch, horizon=horizon, seed=seed)


def assert_rest_to_rest(channels: Channels, q: BaselineQuery):
    shape = (q.batch, q.horizon, q.robot.dof)
    assert channels.q.shape == channels.qd.shape == channels.qdd.shape == shape
    assert torch.isfinite(channels.q).all() and torch.isfinite(channels.qd).all() and torch.isfinite(channels.qdd).all()
    assert torch.equal(channels.q[:, 0], torch.as_tensor(q.start, dtype=channels.q.dtype).expand(q.batch, -1))
    assert torch.equal(channels.q[:, -1], torch.as_tensor(q.goal, dtype=channels.q.dtype).expand(q.batch, -1))
    for ch in (channels.qd, channels.qdd):
        assert torch.count_nonzero(ch[:, [0, -1]]) == 0


def in_collision(channels: Channels, obstacles) -> torch.Tensor:
    sdf = signed_distance(channels.q, ObstacleTensors.from_obstacles(obstacles, 2, dtype=torch.float64))
    return (sdf - ROBOT.collision_radius).amin(dim=1) < 0


# ---------------------------------------------------------------------------------------
# interface
# ---------------------------------------------------------------------------------------

def test_bent_lines_run_end_to_end_through_the_shared_stage():
    sampler = BentLines()
    assert isinstance(sampler, TrajectorySampler)
    q = query(batch=5, horizon=32)
    assert_rest_to_rest(sampler.sample(q), q)
    verified, timings = run_sampler(sampler, q, polish_iterations=5, length=40)
    assert len(verified.trajectories) == 5 and sorted(verified.order.tolist()) == list(range(5))
    assert all(t.q.shape == (40, 2) for t in verified.trajectories)
    assert isinstance(timings, StageTimings)
    assert timings.sampling >= 0 and timings.polish > 0 and timings.verification > 0
    assert timings.total == pytest.approx(timings.sampling + timings.polish + timings.smoothing + timings.verification)


def test_run_sampler_refuses_channels_of_the_wrong_shape():
    class Short:
        name = "short"

        def sample(self, q):
            return BentLines().sample(BaselineQuery(q.robot, q.start, q.goal, q.obstacles, q.batch, q.horizon - 1))

    with pytest.raises(UnsupportedQuery, match="shape"):
        run_sampler(Short(), query(), polish_iterations=0, length=16)


# ---------------------------------------------------------------------------------------
# Stoch-GPMP
# ---------------------------------------------------------------------------------------

def test_gp_prior_mean_is_rest_to_rest_and_the_mean_minimises_the_prior_cost():
    h = 16
    prior = gp_prior(h, 0.1, 1e-4, 1e-4)
    mean = torch.as_tensor(prior.mean(START, GOAL))  # (d, 2H)
    q, v = mean[:, 0::2].T, mean[:, 1::2].T
    # soft start/goal factors (sigma 1e-4): the mean's ends are close, the sampler sets them exactly
    assert torch.allclose(q[0], torch.as_tensor(START), atol=1e-4)
    assert torch.allclose(q[-1], torch.as_tensor(GOAL), atol=1e-4)
    assert v[[0, -1]].abs().max() < 1e-4
    # the covariance factor reproduces the tiny endpoint variance and a wide middle
    std = np.sqrt((prior.covariance_factor ** 2).sum(axis=1))
    assert std[0] < 2e-4 and std[2 * (h // 2)] > 0.05 * 0.1
    # any perturbation with fixed endpoints costs more GP energy than the mean
    bump = torch.zeros_like(q)
    bump[1:-1, 1] = 0.05 * torch.sin(torch.linspace(0, np.pi, h))[1:-1]
    assert gp_cost(q + bump, v, 0.1) > gp_cost(q, v, 0.1)


def test_stoch_gpmp_returns_rest_to_rest_channels():
    q = query(batch=3, horizon=16)
    channels = StochGPMP(iterations=3, num_samples=8).sample(q)
    assert_rest_to_rest(channels, q)
    again = StochGPMP(iterations=3, num_samples=8).sample(q)
    assert torch.equal(channels.q, again.q)  # seeded


def test_stoch_gpmp_pulls_particles_out_of_an_obstacle_on_the_straight_line():
    q = query(batch=8, horizon=32, seed=1)
    before = in_collision(StochGPMP(iterations=0).sample(q), BLOCK).float().mean().item()
    after = in_collision(StochGPMP(iterations=40, num_samples=32).sample(q), BLOCK).float().mean().item()
    assert before >= 0.5 and after <= before - 0.4, (before, after)


# ---------------------------------------------------------------------------------------
# DDPM (MPD)
# ---------------------------------------------------------------------------------------

def test_exponential_schedule_matches_mpd_and_is_clipped_below_one():
    s = DDPMSchedule()
    betas = s.betas()
    K = s.steps
    mpd = 1e-4 * torch.exp(np.log(1e4) / K * torch.linspace(0, K, K, dtype=torch.float64))  # MPD's formula
    assert torch.allclose(betas[:-1], mpd[:-1], rtol=1e-9)
    assert betas[-1] == 0.999 and torch.all(betas[1:] > betas[:-1])
    abar = s.alphas_cumprod()
    assert 0 < abar[-1] < 1e-4 and torch.isfinite(torch.stack(list(s.coefficients().values()))).all()
    assert DDPMSchedule.from_dict(s.to_dict()) == s


def test_ddpm_path_keeps_clean_endpoints_and_targets_the_noise():
    path = DDPMPath()
    g = torch.Generator().manual_seed(0)
    data, noise = torch.randn(50, 6, 16, generator=g), torch.randn(50, 6, 16, generator=g)
    t = torch.rand(50, generator=g)
    sample = path.sample(noise, data, t)
    assert torch.equal(sample.x_t[..., [0, -1]], data[..., [0, -1]])
    assert torch.equal(sample.target[..., 1:-1], noise[..., 1:-1])
    assert torch.count_nonzero(sample.target[..., [0, -1]]) == 0
    k = (sample.t * 25).round().long()
    assert torch.equal(k, (t * 25).long()) and k.min() >= 0 and k.max() <= 24
    last = path.sample(noise, data, torch.full((50,), 0.999))  # k = 24: almost pure noise
    assert torch.allclose(last.x_t[..., 1:-1], noise[..., 1:-1], atol=0.01 * data.abs().max().item())


class _ExactEpsilon(torch.nn.Module):
    """The optimal epsilon for a data distribution that is a single state x*."""

    def __init__(self, target: torch.Tensor, schedule: DDPMSchedule):
        super().__init__()
        self.target, self.abar, self.K = target, schedule.alphas_cumprod().float(), schedule.steps

    def forward(self, x, t, cond):
        abar = self.abar[(t * self.K).round().long()][:, None, None]
        return (x - abar.sqrt() * self.target) / (1 - abar).sqrt()


def _ddpm_card(network: NetworkConfig, normalisation: Normalisation, schedule: DDPMSchedule, **extra):
    return tiny_card(network, "tiny_ddpm", normalisation, **ddpm_card_fields(schedule), **extra)


def test_reverse_process_with_the_exact_epsilon_returns_the_data_point():
    schedule, h = DDPMSchedule(), 16
    ones = np.ones(2)
    norm = Normalisation(-ones, ones.copy(), ones.copy(), ones.copy())
    s = torch.linspace(0, 1, h)
    start, goal = (torch.as_tensor(p, dtype=torch.float32)[:, None] for p in (START, GOAL))
    line = start + s * (goal - start)
    target = torch.cat([line + 0.2 * torch.sin(np.pi * s), 0.5 * torch.sin(np.pi * s).expand(2, h),
                        0.3 * torch.sin(2 * np.pi * s).expand(2, h)])[None]  # (1, 6, H), rest to rest
    target[0, 2:, [0, -1]] = 0.0
    card = _ddpm_card(NetworkConfig(dof=2, horizon=h), norm, schedule)
    model = LoadedModel(card, _ExactEpsilon(target, schedule), torch.device("cpu"))
    q = query(batch=3, horizon=h, obstacles=())
    channels = DiffusionSampler(model, DiffusionMode.PRIOR).sample(q)
    expected = norm.decode(target)
    for got, want in zip((channels.q, channels.qd, channels.qdd), expected):
        assert torch.allclose(got.float(), want.expand(3, -1, -1), atol=1e-4)


@pytest.fixture(scope="module")
def tiny_ddpm(tmp_path_factory):
    """~100 steps of DDPM training of a tiny net (base 8, horizon 32), saved and loaded."""
    torch.set_num_threads(1)
    q, qd, qdd, ctx = tiny_expert_arrays(horizon=32)
    config = TrainConfig(steps=100, batch_size=32, learning_rate=2e-3, validate_every=50, base_channels=8,
                         validation_fraction=0.2)
    data = prepare_data(ROBOT, q, qd, qdd, ctx, config)
    schedule = DDPMSchedule()
    torch.manual_seed(0)
    untrained = TemporalUNet(NetworkConfig(dof=2, horizon=32, base_channels=8))
    with torch.no_grad():
        before = ddpm_loss(untrained, data.val_x, data.val_c, schedule, torch.Generator().manual_seed(3))
    outcome = train_ddpm(ROBOT, data, config, horizon=32, progress=False)
    with torch.no_grad():
        after = ddpm_loss(outcome.network, data.val_x, data.val_c, schedule, torch.Generator().manual_seed(3))
    directory = tmp_path_factory.mktemp("ddpm")
    card = save_checkpoint(directory, outcome.network,
                           _ddpm_card(outcome.network.config, outcome.normalisation, schedule, metrics=outcome.metrics))
    return load_checkpoint(card), before, after, outcome


def test_short_ddpm_training_lowers_the_epsilon_loss(tiny_ddpm):
    _, before, after, outcome = tiny_ddpm
    assert before.shape == (3,)
    assert after.sum() < 0.8 * before.sum(), (before, after)
    assert outcome.metrics["objective"] == "ddpm" and outcome.metrics["diffusion"]["steps"] == 25


@pytest.mark.parametrize("mode", list(DiffusionMode))
def test_diffusion_sampler_runs_in_every_mode(tiny_ddpm, mode):
    model = tiny_ddpm[0]
    q = query(batch=4, horizon=32, seed=2)
    sampler = DiffusionSampler(model, mode)
    channels = sampler.sample(q)
    assert_rest_to_rest(channels, q)
    assert sampler.name == f"mpd_{mode.value}"


def test_guidance_after_the_prior_lowers_the_collision_hinge(tiny_ddpm):
    model = tiny_ddpm[0]
    q = query(batch=6, horizon=32, seed=3)
    obstacles = ObstacleTensors.from_obstacles(BLOCK, 2, dtype=torch.float64)
    hinge = {mode: collision_hinge(DiffusionSampler(model, mode).sample(q).q, obstacles, ROBOT.collision_radius, 0.03)
             for mode in (DiffusionMode.PRIOR, DiffusionMode.PRIOR_THEN_GUIDE)}
    assert hinge[DiffusionMode.PRIOR].sum() > 0
    assert hinge[DiffusionMode.PRIOR_THEN_GUIDE].sum() < 0.5 * hinge[DiffusionMode.PRIOR].sum()


def test_diffusion_sampler_refuses_flow_checkpoints_and_wrong_horizons(tiny_ddpm, tmp_path):
    model = tiny_ddpm[0]
    flow = LoadedModel(replace(model.card, objective="flow_matching", path="linear", diffusion=None), model.network,
                       model.device)
    with pytest.raises(CheckpointError, match="ddpm"):
        DiffusionSampler(flow)
    with pytest.raises(UnsupportedQuery, match="horizon"):
        DiffusionSampler(model).sample(query(horizon=16))


@pytest.mark.parametrize("path_name", ["linear", "cubic"])
def test_flowmp_sampler_returns_rest_to_rest_channels_for_each_path(tmp_path, path_name):
    """FlowMP behind the benchmark interface (guided and prior only), any path."""
    from flowmp.models.baselines.flowmp import FlowMPSampler, recommended_weights
    from flowmp.models.field.path import get_path
    from flowmp.models.field.training import train_field
    from flowmp.models.requests import Solver

    q, qd, qdd, ctx = tiny_expert_arrays(n_contexts=6, per_context=2)
    config = TrainConfig(steps=2, batch_size=8, validate_every=1, base_channels=8, validation_fraction=0.0)
    data = prepare_data(ROBOT, q, qd, qdd, ctx, config)
    outcome = train_field(ROBOT, data, get_path(path_name), config, horizon=32, progress=False)
    card = save_checkpoint(tmp_path, outcome.network, tiny_card(outcome.network.config, "m", outcome.normalisation,
                                                                outcome.metrics, path=path_name))
    model = load_checkpoint(card)
    for weight in (0.0, 1.0):
        sampler = FlowMPSampler(model, Solver.RK4, 2, recommended_weights(model, weight))
        assert sampler.evaluations == 8
        assert_rest_to_rest(sampler.sample(query()), query())
    with pytest.raises(UnsupportedQuery, match="horizon"):
        FlowMPSampler(model).sample(query(horizon=64))
