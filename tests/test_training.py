"""Training lowers the flow-matching loss; checkpoints round-trip through safetensors + card."""
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from flowmp.models.field.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from flowmp.models.field.path import get_path
from flowmp.models.field.training import TrainConfig, flow_matching_loss, prepare_data, train_field
from flowmp.models.robots import get_robot
from flowmp.models.splines import via_point_operators

from .conftest import tiny_card


def tiny_expert_arrays(n_contexts=24, per_context=4, horizon=32, seed=0):
    """Rest-to-rest quintic splines through random via-points (no obstacles)."""
    rng = np.random.default_rng(seed)
    d0, d1, d2 = via_point_operators(4, horizon)
    starts = rng.uniform(-0.9, 0.9, size=(n_contexts, 2))
    goals = rng.uniform(-0.9, 0.9, size=(n_contexts, 2))
    line = np.linspace(0, 1, 6)[None, :, None]
    base = starts[:, None] + line * (goals - starts)[:, None]
    via = np.repeat(base, per_context, axis=0)
    via[:, 1:-1] += rng.normal(0, 0.1, size=via[:, 1:-1].shape)
    ev = lambda m: np.einsum("lk,nkd->nld", m, via).astype(np.float32)
    return ev(d0), ev(d1), ev(d2), np.repeat(np.arange(n_contexts), per_context)


def test_short_training_run_lowers_the_loss(tmp_path):
    robot = get_robot("point_mass_2d")
    q, qd, qdd, ctx = tiny_expert_arrays()
    config = TrainConfig(steps=150, batch_size=32, learning_rate=2e-3, validate_every=50, base_channels=8,
                         validation_fraction=0.2)
    data = prepare_data(robot, q, qd, qdd, ctx, config)
    # validation contexts are held out of training (reversal doubles both splits)
    assert len(data.val_x) == 2 * 5 * 4 and len(data.train_x) == 2 * 19 * 4
    path = get_path("linear")
    torch.manual_seed(0)
    from flowmp.models.field.network import NetworkConfig, TemporalUNet
    untrained = TemporalUNet(NetworkConfig(dof=2, horizon=32, base_channels=8, output=config.output, spline_ctrl=16))
    untrained.set_channel_scales(data.normalisation.velocity_scale, data.normalisation.acceleration_scale)
    g = torch.Generator().manual_seed(3)
    noise, t = torch.randn(data.val_x.shape, generator=g), torch.rand(len(data.val_x), generator=g)
    with torch.no_grad():
        before = flow_matching_loss(untrained, path, data.val_x, data.val_c, noise=noise, t=t).sum().item()
    outcome = train_field(robot, data, path, config, horizon=32, progress=False)
    with torch.no_grad():
        after = flow_matching_loss(outcome.network, path, data.val_x, data.val_c, noise=noise, t=t).sum().item()
    assert after < 0.7 * before
    assert set(outcome.metrics["val_loss"]) == {"position", "velocity", "acceleration"}

    card = tiny_card(outcome.network.config, "tiny", outcome.normalisation, outcome.metrics)
    card_path = save_checkpoint(tmp_path, outcome.network, card)
    loaded = load_checkpoint(card_path)
    # card -> JSON -> card is the same card, with the weights' name and sha256 added
    assert loaded.card == replace(card, weights="tiny.safetensors", sha256=loaded.sha256)
    assert loaded.card.training.val_loss.position == outcome.metrics["val_loss"]["position"]
    x = data.val_x[:4]
    tt = torch.full((4,), 0.5)
    with torch.no_grad():
        assert torch.allclose(loaded.network(x, tt, data.val_c[:4]), outcome.network(x, tt, data.val_c[:4]))
    assert json.loads(card_path.read_text())["sha256"] == loaded.sha256

    # a tampered weights file is refused with a clear error, never silently loaded
    weights = tmp_path / "tiny.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(card_path)


def test_normalisation_round_trips():
    robot = get_robot("point_mass_2d")
    q, qd, qdd, ctx = tiny_expert_arrays(n_contexts=6, per_context=2)
    data = prepare_data(robot, q, qd, qdd, ctx, TrainConfig(reverse_augment=False, validation_fraction=0.0))
    back = data.normalisation.decode(data.train_x)
    order = np.argsort(np.arange(len(q)))
    assert np.allclose(back[0].numpy(), q[order], atol=1e-5)
    assert np.allclose(back[1].numpy(), qd[order], atol=1e-4)
    # the scaled derivative channels have unit RMS on the training set
    d = 2
    assert torch.allclose(data.train_x[:, d:2 * d].pow(2).mean(dim=(0, 2)).sqrt(), torch.ones(2), atol=1e-3)


def test_endpoint_head_starts_and_ends_at_rest_where_asked():
    from flowmp.models.field.network import NetworkConfig, TemporalUNet

    torch.manual_seed(0)
    net = TemporalUNet(NetworkConfig(dof=3, horizon=32, base_channels=8, output="endpoint_spline", spline_ctrl=16))
    net.set_channel_scales(np.full(3, 1.5), np.full(3, 8.0))
    cond = torch.rand(5, 6) * 2 - 1
    with torch.no_grad():
        x1 = net.predict_endpoint(torch.randn(5, 9, 32), torch.rand(5), cond)
    assert torch.allclose(x1[:, :3, 0], cond[:, :3], atol=1e-6) and torch.allclose(x1[:, :3, -1], cond[:, 3:], atol=1e-6)
    assert x1[:, 3:, [0, -1]].abs().max() < 1e-4


@pytest.mark.parametrize("path_name", ["quadratic", "cubic"])
def test_higher_order_path_trains_saves_and_plans(tmp_path, path_name):
    """A tiny model on a higher-order path: its loss falls, its checkpoint round-trips, and
    the planner samples it through the path's flow-time ODE to trajectories that start and
    end where asked."""
    from flowmp.models.planner import plan
    from flowmp.models.requests import PlanRequest, ReturnMode, Solver

    robot = get_robot("point_mass_2d")
    q, qd, qdd, ctx = tiny_expert_arrays()
    config = TrainConfig(steps=80, batch_size=32, learning_rate=2e-3, validate_every=40, base_channels=8,
                         validation_fraction=0.2)
    data = prepare_data(robot, q, qd, qdd, ctx, config)
    path = get_path(path_name)
    outcome = train_field(robot, data, path, config, horizon=32, progress=False)
    history = outcome.metrics["history"]
    assert sum(history[-1]["val"].values()) < sum(history[0]["val"].values())
    assert outcome.network.config.extra_input_channels == path.extra_channels(2) > 0
    card_path = save_checkpoint(tmp_path, outcome.network,
                                tiny_card(outcome.network.config, "tiny", outcome.normalisation, outcome.metrics,
                                          path=path_name))
    model = load_checkpoint(card_path)
    assert model.path == path_name
    from flowmp.models.registry import ModelRegistry
    assert "tiny" in ModelRegistry.from_directory(tmp_path, device="cpu").models  # its load check feeds the extra channels
    result = plan(model, PlanRequest(robot=robot.name, start=(-0.5, -0.5), goal=(0.5, 0.4), num_trajectories=4,
                                     length=40, steps=4, solver=Solver.RK4, polish_iterations=0, seed=0,
                                     return_mode=ReturnMode.ALL))
    assert len(result.trajectories) == 4
    for traj in result.trajectories:
        assert traj.q.shape == (40, 2)
        assert np.allclose(traj.q[0], (-0.5, -0.5)) and np.allclose(traj.q[-1], (0.5, 0.4))


def test_registry_skips_cards_of_other_objectives(tmp_path):
    from flowmp.models.registry import ModelRegistry

    robot = get_robot("point_mass_2d")
    q, qd, qdd, ctx = tiny_expert_arrays(n_contexts=6, per_context=2)
    config = TrainConfig(steps=2, batch_size=8, validate_every=1, base_channels=8, validation_fraction=0.0)
    data = prepare_data(robot, q, qd, qdd, ctx, config)
    outcome = train_field(robot, data, get_path("linear"), config, horizon=32, progress=False)
    from flowmp.models.baselines.diffusion import DDPMSchedule, ddpm_card_fields

    config = outcome.network.config
    save_checkpoint(tmp_path, outcome.network, tiny_card(config, "flow", outcome.normalisation, outcome.metrics))
    save_checkpoint(tmp_path, outcome.network, tiny_card(config, "diffusion", outcome.normalisation, outcome.metrics,
                                                         **ddpm_card_fields(DDPMSchedule())))
    registry = ModelRegistry.from_directory(tmp_path, "cpu")
    assert set(registry.models) == {"flow"} and not registry.errors


@pytest.mark.parametrize("extra,objective,path_name", [([], "ddpm", "ddpm"), (["--path", "cubic"], "flow_matching", "cubic")])
def test_cli_train_writes_a_card_for_each_objective_and_path(tmp_path, extra, objective, path_name):
    from flowmp.models.experts import ExpertSet
    from flowmp.service.cli import main

    q, qd, qdd, ctx = tiny_expert_arrays(n_contexts=8, per_context=2)
    dataset = tmp_path / "tiny.npz"
    ExpertSet(q, qd, qdd, q[:, 0].copy(), q[:, -1].copy(), ctx,
              {"robot": "point_mass_2d", "scene": "simple2d", "horizon": 32, "counts": {"trajectories": 16}}).save(dataset)
    objective_args = ["--objective", "ddpm"] if objective == "ddpm" else []
    assert main(["train", "--dataset", str(dataset), "--out", str(tmp_path), "--id", "m", "--steps", "3",
                 "--batch-size", "8", "--base-channels", "8", "--validate-every", "3", "--quiet",
                 *objective_args, *extra]) == 0
    card = json.loads((tmp_path / "m.json").read_text())
    assert card["objective"] == objective and card["path"] == path_name
    model = load_checkpoint(tmp_path / "m.json")
    assert model.network.config.extra_input_channels == (4 if path_name == "cubic" else 0)
    from flowmp.models.card import UNCALIBRATED

    assert model.card.recommended == UNCALIBRATED  # until calibrated: the paper's setting
    assert model.card.dataset.file == "tiny.npz" and model.card.dataset.trajectories == 16
    assert model.card.training.command.startswith("flowmp ") and model.card.training.config.steps == 3
    assert (model.card.diffusion is not None) == (objective == "ddpm")


def test_flow_times_draw_their_anchor_share_at_the_few_step_times():
    from flowmp.models.field.training import FEW_STEP_TIMES, flow_times

    uniform = flow_times(4000, TrainConfig(), torch.Generator().manual_seed(0))
    assert torch.equal(uniform, torch.rand(4000, generator=torch.Generator().manual_seed(0)))  # as before anchors
    t = flow_times(4000, TrainConfig(anchor_fraction=0.5), torch.Generator().manual_seed(0))
    anchored = torch.isin(t, torch.tensor(FEW_STEP_TIMES))
    assert 0.45 < anchored.float().mean() < 0.55
    assert {float(v) for v in t[anchored].unique()} == set(FEW_STEP_TIMES)
    assert ((t >= 0) & (t < 1)).all()


def test_prepare_data_keeps_a_given_normalisation_and_split():
    from flowmp.models.field.normalisation import Normalisation

    robot = get_robot("point_mass_2d")
    q, qd, qdd, ctx = tiny_expert_arrays(n_contexts=6, per_context=2)
    ones = np.ones(2)
    given = Normalisation(-ones, ones.copy(), ones * 3, ones * 7)
    validation = np.zeros(len(q), dtype=bool)
    validation[:2] = True                                   # context 0's two rows
    config = TrainConfig(validation_fraction=0.5, reverse_augment=False)
    data = prepare_data(robot, q, qd, qdd, ctx, config, normalisation=given, validation=validation)
    assert data.normalisation is given and len(data.val_x) == 2 and len(data.train_x) == len(q) - 2
    assert torch.allclose(data.val_x, given.encode(*(torch.as_tensor(a[:2]) for a in (q, qd, qdd))))
    measured = prepare_data(robot, q, qd, qdd, ctx, config)
    assert measured.normalisation.to_dict() != given.to_dict() and len(measured.val_x) == 3 * 2
