"""Honest errors (ARCHITECTURE.md §7): the known causes of 500s fixed at their source. A duration or
limits so small that the waypoint interval underflows are refused with 422 naming the field; a
broken checkpoint (a card of the wrong shape, bad weights, a missing tensor) costs only its own
model, and /health says which; error lists stay short."""
from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from flowmp.models.field.checkpoint import file_sha256
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import Limits, PlanRequest
from flowmp.models.resolve import MIN_DT_S, PlanInputError, resolve_request
from flowmp.service.schemas import MAX_ERROR_ITEMS

from .conftest import TINY_MODEL_ID, run_server, tiny_settings, write_tiny_checkpoint

BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.9, -0.9], "goal": [0.9, 0.9],
        "num_trajectories": 4, "seed": 1, "fallback": "never"}
TINY = 5e-324  # the smallest float64: every interval derived from it underflows


@pytest.fixture(scope="module")
def http(base_url):
    with httpx.Client(base_url=base_url, timeout=30.0) as client:
        yield client


UNDERFLOWS = [  # (body change, the field the 422 names)
    ({"duration": TINY}, "duration"),
    ({"duration": 1e-300}, "duration"),
    ({"duration": MIN_DT_S * 62, "length": 64}, "duration"),  # just under one MIN_DT_S per segment
    ({"limits": {"max_velocity": [1.0, TINY]}}, "limits.max_velocity[1]"),
    ({"limits": {"max_acceleration": [TINY, 1.0]}}, "limits.max_acceleration[0]"),
    ({"limits": {"max_jerk": [1e-300, 1e-300]}}, "limits.max_jerk[0]"),
    ({"limits": {"velocity_scale": TINY}}, "limits.velocity_scale"),
    ({"limits": {"acceleration_scale": TINY, "jerk_scale": TINY}}, "limits.acceleration_scale"),
    ({"limits": {"jerk_scale": TINY}}, "limits.jerk_scale"),
]


@pytest.mark.parametrize("change, field", UNDERFLOWS, ids=[f for _, f in UNDERFLOWS])
def test_underflowing_duration_or_limits_are_422_naming_the_field(http, change, field):
    response = http.post("/plan", json={**BODY, **change})
    assert response.status_code == 422, response.text
    detail = response.json()["detail"][0]
    assert detail["field"] == field and "too s" in detail["reason"] and detail["type"] == "plan_input"


def test_the_slowest_accepted_limits_still_plan(http):
    """Just above the floors (the span crossed within 1e5 s) the planner gives finite durations."""
    span = 2.0
    limits = {"max_velocity": [1.01 * span / 1e5] * 2, "max_acceleration": [1.01 * 4 * span / 1e10] * 2,
              "max_jerk": [1.01 * 32 * span / 1e15] * 2}
    answer = http.post("/plan", json={**BODY, "scene": None, "limits": limits, "return": "all"})
    assert answer.status_code == 200, answer.text
    durations = [t["duration"] for t in answer.json()["trajectories"]]
    assert durations and all(np.isfinite(durations)) and min(durations) > 1e4


def test_the_shortest_accepted_duration_plans(http):
    answer = http.post("/plan", json={**BODY, "duration": MIN_DT_S * 63 * 1.01, "length": 64, "return": "all"})
    assert answer.status_code == 200, answer.text
    assert answer.json()["status"] in {"SUCCESS", "NO_VALID_TRAJECTORY"}


def test_in_process_callers_get_the_same_typed_error(tiny_checkpoints):
    model = ModelRegistry.from_directory(tiny_checkpoints, "cpu").models[TINY_MODEL_ID]
    request = PlanRequest(robot="point_mass_2d", start=(-0.9, -0.9), goal=(0.9, 0.9), duration=TINY)
    with pytest.raises(PlanInputError) as err:
        resolve_request(request, model)
    assert err.value.field == "duration"
    with pytest.raises(PlanInputError) as err:
        resolve_request(PlanRequest(robot="point_mass_2d", start=(-0.9, -0.9), goal=(0.9, 0.9),
                                    limits=Limits(max_jerk=(1.0, TINY))), model)
    assert err.value.field == "limits.max_jerk[1]"


def test_error_lists_are_capped(http):
    bad = [{"type": "sphere", "center": [0.0, 0.0], "radius": -1.0}] * 200
    response = http.post("/plan", json={**BODY, "obstacles": bad})
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert len(detail) == MAX_ERROR_ITEMS
    assert detail[0]["field"] == "obstacles[0].radius"
    assert detail[-1]["type"] == "truncated" and f"{200 - MAX_ERROR_ITEMS + 1} more" in detail[-1]["reason"]


# --- broken checkpoints: only that model is unavailable ---------------------------------

def _edit_card(change):
    def edit(directory: Path, card: Path) -> None:
        card.write_text(json.dumps(change(json.loads(card.read_text()))))
    return edit


def _rewrite_weights(change):
    """Change the weights' tensors and re-sign them in the card (so the sha256 check passes)."""
    def edit(directory: Path, card: Path) -> None:
        weights = directory / "broken.safetensors"
        tensors = load_file(str(weights))
        change(tensors)
        save_file(tensors, str(weights))
        data = json.loads(card.read_text())
        data["sha256"] = file_sha256(weights)
        card.write_text(json.dumps(data))
    return edit


def _garbage_weights(directory: Path, card: Path) -> None:
    weights = directory / "broken.safetensors"
    weights.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{\"a\":1}x")  # a header of the wrong shape
    data = json.loads(card.read_text())
    data["sha256"] = file_sha256(weights)
    card.write_text(json.dumps(data))


def _first(tensors: dict) -> str:
    return sorted(tensors)[0]


BROKEN = {  # name -> how the second checkpoint is broken
    "card-is-a-list": _edit_card(lambda c: [1, 2, 3]),
    "card-network-is-a-number": _edit_card(lambda c: {**c, "network": 5}),
    "card-channel-mults-empty": _edit_card(lambda c: {**c, "network": {**c["network"], "channel_mults": []}}),
    "card-horizon-too-short": _edit_card(lambda c: {**c, "network": {**c["network"], "horizon": 3}}),
    "card-missing-key": _edit_card(lambda c: {k: v for k, v in c.items() if k != "normalisation"}),
    "card-weights-null": _edit_card(lambda c: {**c, "weights": None}),
    "card-weights-a-path": _edit_card(lambda c: {**c, "weights": "../broken.safetensors"}),
    "card-unknown-robot": _edit_card(lambda c: {**c, "robot": "unicycle"}),
    "card-unknown-scene": _edit_card(lambda c: {**c, "scene": "atlantis"}),
    "card-nan-normalisation": _edit_card(lambda c: {**c, "normalisation": {**c["normalisation"], "lower": [np.nan, -1]}}),
    "card-empty-range": _edit_card(lambda c: {**c, "normalisation": {**c["normalisation"], "upper": [-1.0, 1.0]}}),
    "weights-not-safetensors": lambda d, c: (d / "broken.safetensors").write_bytes(b"not the weights"),
    "weights-bad-header": _garbage_weights,
    "weights-missing-file": lambda d, c: (d / "broken.safetensors").unlink(),
    "weights-missing-tensor": _rewrite_weights(lambda t: t.pop(_first(t))),
    "weights-wrong-shape": _rewrite_weights(lambda t: t.update({_first(t): torch.zeros(3)})),
    "weights-nan": _rewrite_weights(lambda t: t.update({k: v * np.nan for k, v in t.items()})),
}


def _with_broken(directory: Path, name: str) -> Path:
    write_tiny_checkpoint(directory)
    card = write_tiny_checkpoint(directory, "broken", seed=1)
    BROKEN[name](directory, card)
    return card


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_checkpoint_costs_only_its_own_model(tmp_path, name):
    _with_broken(tmp_path, name)
    registry = ModelRegistry.from_directory(tmp_path, "cpu")
    assert sorted(registry.models) == [TINY_MODEL_ID]
    assert len(registry.errors) == 1 and "broken" in registry.errors[0]


@pytest.mark.parametrize("name", ["card-is-a-list", "weights-bad-header", "weights-missing-tensor"])
def test_health_names_the_unavailable_model_and_the_others_serve(tmp_path, name):
    _with_broken(tmp_path, name)
    with run_server(tiny_settings(tmp_path, warmup=False)) as running:
        with httpx.Client(base_url=running.base_url, timeout=30.0) as client:
            health = client.get("/health").json()
            assert health["status"] == "degraded" and health["ready"] and health["models"] == [TINY_MODEL_ID]
            assert len(health["errors"]) == 1 and "broken" in health["errors"][0]
            assert client.get("/ready").status_code == 200  # one model serves: /plan is open
            assert client.post("/plan", json=BODY).status_code == 200
            missing = client.post("/plan", json={**BODY, "model": "broken"})
            assert missing.status_code == 404 and missing.json()["detail"][0]["field"] == "model"


def test_a_model_whose_warm_up_cannot_finish_is_dropped(tmp_path, monkeypatch):
    """A card whose recommended settings make even the tiny warm-up plan endless (a million
    solver steps) would hold start-up forever: its warm-up has a deadline, and it is dropped."""
    import flowmp.service.routers.deps as deps

    monkeypatch.setattr(deps, "WARMUP_TIMEOUT_S", 10.0)
    write_tiny_checkpoint(tmp_path)
    card = write_tiny_checkpoint(tmp_path, "broken", seed=1)
    _edit_card(lambda c: {**c, "recommended": {**c["recommended"], "steps": 10**6}})(tmp_path, card)
    with run_server(tiny_settings(tmp_path, warmup=True)) as running:
        with httpx.Client(base_url=running.base_url, timeout=30.0) as client:
            health = client.get("/health").json()
    assert health["models"] == [TINY_MODEL_ID] and health["status"] == "degraded"
    assert len(health["errors"]) == 1 and "broken" in health["errors"][0] and "warm-up" in health["errors"][0]
