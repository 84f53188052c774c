"""`flowmp calibrate` on a tiny random checkpoint: every grid is measured and the card's
recommendation is one of the measured rows, chosen by the documented rule."""
import json
from pathlib import Path

import torch

from flowmp.models.calibration import (EXTRA_EVERY, GUIDANCE_GRID, POLISH_GRID, SOLVER_GRID, calibrate_card,
                                       calibration_requests)
from flowmp.models.card import read_card
from flowmp.models.scenes import ObstacleTensors, load_scene, signed_distance

from .conftest import write_tiny_checkpoint


def test_calibration_writes_a_measured_recommendation(tmp_path):
    card_path = write_tiny_checkpoint(tmp_path)
    calibrate_card(card_path, queries=2, seed=7, progress=False)
    rec = json.loads(card_path.read_text())["recommended"]
    table = rec["solver_table"]
    assert len(table) == 1 + sum(len(v) for v in SOLVER_GRID.values())
    assert (table[0]["solver"], table[0]["steps"]) == ("rk4", 30)  # the paper's setting, the reference
    assert {"solver": rec["solver"], "steps": rec["steps"]} in [{"solver": r["solver"], "steps": r["steps"]} for r in table]
    assert [r["collision"] for r in rec["guidance_table"]] == list(GUIDANCE_GRID)
    assert rec["guidance"]["collision"] in GUIDANCE_GRID
    assert [r["polish_iterations"] for r in rec["polish_table"]] == list(POLISH_GRID)
    assert rec["polish_iterations"] in POLISH_GRID
    eligible = [r for r in table[1:] if r["success"] >= table[0]["success"] - 0.01] or table[:1]
    assert min(r["evaluations"] for r in eligible) == next(
        r["evaluations"] for r in table if (r["solver"], r["steps"]) == (rec["solver"], rec["steps"]))
    assert "unguided" in rec["chosen_by"]
    # guidance is swept from the flow time at which it acts for the chosen setting
    from flowmp.models.requests import Solver
    from flowmp.models.sampler import guidance_start
    start = guidance_start(Solver(rec["solver"]), rec["steps"])
    assert rec["guidance"]["start_fraction"] == start
    assert {r["start_fraction"] for r in rec["guidance_table"]} == {start}
    assert ("guidance from t = 0" in rec["chosen_by"]) == (start == 0.0)


def test_calibration_measures_the_field_alone(tiny_checkpoints, monkeypatch):
    """The fallback stage would lend the field its successes: calibration must never run it."""
    from flowmp.models import calibration
    from flowmp.models.field.checkpoint import load_checkpoint

    model = load_checkpoint(next(tiny_checkpoints.glob("*.json")))
    seen = []
    real_plan = calibration.plan
    monkeypatch.setattr(calibration, "plan", lambda m, r: seen.append(r.fallback) or real_plan(m, r))
    rows = calibration.measure(model, calibration.calibration_requests(model.card, 2, seed=3), steps=1,
                               polish_iterations=0)
    assert len(seen) == 2 and {f.value for f in seen} == {"never"}
    assert 0.0 <= rows["success"] <= 1.0


def test_calibration_queries_include_unseen_obstacles():
    card = read_card(Path(__file__).parents[1] / "models" / "checkpoints" / "point_mass_2d-dense2d.json")
    requests = calibration_requests(card, 6, seed=7)
    with_extra = [r for r in requests if r.obstacles]
    assert len(with_extra) == 6 // EXTRA_EVERY and all(r.scene == "dense2d" for r in requests)
    scene = load_scene("dense2d")
    for r in with_extra:  # start and goal are free of the added obstacles too
        points = torch.tensor([r.start, r.goal], dtype=torch.float64)
        tensors = ObstacleTensors.from_obstacles(tuple(scene.obstacles) + r.obstacles, 2, dtype=torch.float64)
        assert torch.all(signed_distance(points, tensors) > 0)
    # every third, or none (the aggregation's scene-only requests); the same queries where none is added
    assert [bool(r.obstacles) for r in calibration_requests(card, 6, seed=7, extra_every=3)] == [False, False, True] * 2
    alone = calibration_requests(card, 6, seed=7, extra_every=0)
    assert not any(r.obstacles for r in alone) and alone[0].start == requests[0].start
