"""Dataset aggregation: the fallback's solutions of the requests a field fails alone join its expert
data, and the field is fine-tuned on the union (real OMPL, Coal, Ruckig; a tiny random field that
cannot find its way through maze2d)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from flowmp.models.aggregate import fallback_experts
from flowmp.models.card import Recommendation, read_card
from flowmp.models.experts import ExpertSet
from flowmp.models.field.checkpoint import load_checkpoint, save_checkpoint
from flowmp.models.field.network import NetworkConfig, TemporalUNet
from flowmp.models.field.normalisation import Normalisation
from flowmp.models.requests import GuidanceWeights, PlanRequest, ReturnMode, Solver
from flowmp.models.scenes import ObstacleTensors, load_scene, signed_distance

from .conftest import tiny_card
from .test_training import tiny_expert_arrays


@pytest.fixture(scope="module")
def maze_field(tmp_path_factory):
    """An untrained field for maze2d (horizon 32) and the tiny expert splines as its 'data'."""
    torch.manual_seed(0)
    network = TemporalUNet(NetworkConfig(dof=2, horizon=32, base_channels=8, channel_mults=(1, 2)))
    ones = np.ones(2)
    card = tiny_card(network.config, "maze_field", scene="maze2d",
                     normalisation=Normalisation(-ones, ones.copy(), ones.copy(), ones * 5),
                     recommended=Recommendation(solver=Solver.EULER, steps=2, polish_iterations=10,
                                                guidance=GuidanceWeights(collision=0.0), chosen_by="a test"))
    directory = tmp_path_factory.mktemp("maze_field")
    card_path = save_checkpoint(directory, network, card)
    q, qd, qdd, context = tiny_expert_arrays(n_contexts=6, per_context=2, horizon=32)
    expert = ExpertSet(q=q, qd=qd, qdd=qdd, start=q[:, 0], goal=q[:, -1], context=context,
                       metadata={"robot": "point_mass_2d", "scene": "maze2d", "horizon": 32, "contexts": 6})
    expert.save(directory / "expert.npz")
    return card_path, directory / "expert.npz"


def test_the_fallbacks_solutions_are_rest_to_rest_free_and_end_where_asked(maze_field):
    model = load_checkpoint(maze_field[0])
    requests = [PlanRequest(robot="point_mass_2d", scene="maze2d", start=s, goal=g, num_trajectories=4, seed=1,
                            length=32, polish_iterations=10, return_mode=ReturnMode.ALL)
                for s, g in (((-0.85, 0.85), (0.85, -0.85)), ((0.85, 0.85), (-0.85, -0.85)))]
    failed, solutions = fallback_experts(model, requests, per_query=2, progress=False)
    assert failed == [0, 1] and len(solutions) >= 2 and {i for i, *_ in solutions} <= {0, 1}
    scene = ObstacleTensors.from_obstacles(load_scene("maze2d").obstacles, 2, dtype=torch.float64)
    for i, q, dq, ddq in solutions:
        assert q.shape == dq.shape == ddq.shape == (32, 2)
        assert np.allclose(q[0], requests[i].start, atol=1e-9) and np.allclose(q[-1], requests[i].goal, atol=1e-9)
        assert np.abs(dq[[0, -1]]).max() < 1e-9 and np.abs(ddq[[0, -1]]).max() < 1e-9
        assert float(signed_distance(torch.as_tensor(q), scene).min()) > 0.0
        # the phase derivative is the path's: the chord between waypoints ~ dQ/ds / 31
        assert np.allclose(np.diff(q, axis=0), 0.5 * (dq[1:] + dq[:-1]) / 31, atol=0.02)
        # and d2Q/ds2 integrates to dQ/ds: the best scale between them is 1 (a factor T off, not
        # T^2, would make it ~T, several seconds across the maze)
        integral = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (ddq[1:] + ddq[:-1]) / 31, axis=0)])
        scale = float((integral * dq).sum() / (integral * integral).sum())
        assert 0.75 < scale < 1.33, scale


def test_the_cli_fine_tunes_on_the_aggregated_data_and_refuses_to_overwrite(maze_field, tmp_path, capsys):
    from flowmp.service.cli import main

    card_path, data_path = maze_field
    assert main(["aggregate", str(card_path), "--dataset", str(data_path), "--out", str(card_path.parent)]) == 2
    assert "overwrite" in capsys.readouterr().err
    assert main(["aggregate", str(card_path), "--dataset", str(data_path), "--queries", "0",
                 "--out", str(tmp_path)]) == 2
    assert "--queries" in capsys.readouterr().err and not list(tmp_path.iterdir())
    assert main(["aggregate", str(card_path), "--dataset", str(data_path), "--data-out", str(data_path),
                 "--out", str(tmp_path)]) == 2
    assert "overwrite the expert data" in capsys.readouterr().err
    out = tmp_path / "tuned"
    assert main(["aggregate", str(card_path), "--dataset", str(data_path), "--out", str(out), "--queries", "2",
                 "--per-query", "1", "--repeats", "3", "--steps", "40", "--validate-every", "20",
                 "--data-out", str(tmp_path / "aggregated.npz"), "--quiet"]) == 0
    base, tuned = read_card(card_path), read_card(out / "maze_field.json")
    record = tuned.aggregation
    assert record.base == base.id and record.queries == 2 and record.failed >= 1 and 1 <= record.added <= 2
    assert tuned.training.command.startswith("flowmp aggregate") and tuned.training.config.steps == 40
    assert tuned.normalisation.to_dict() == base.normalisation.to_dict() and tuned.sha256 != base.sha256
    data, original = ExpertSet.load(tmp_path / "aggregated.npz"), ExpertSet.load(data_path)
    assert len(data) == len(original) + 3 * record.added and tuned.dataset.file == "aggregated.npz"
    assert np.array_equal(data.q[:len(original)], original.q)
    assert data.context[len(original):].min() > original.context.max()        # new contexts
    assert data.metadata["aggregated"]["base"] == base.id and tuned.dataset.trajectories == len(data)
    assert tuned.dataset.contexts == 6 + record.failed
    assert not torch.equal(load_checkpoint(out / "maze_field.json").network.inp.weight,
                           load_checkpoint(card_path).network.inp.weight)
