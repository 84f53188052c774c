"""The typed model card (models.card): every shipped and study card loads as it is written,
round-trips through JSON, and a missing or unknown key is an error naming the key and file."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from flowmp.models.card import (UNCALIBRATED, CheckpointError, ModelCard, card_from_json, card_to_json, read_card,
                                write_card)
from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.field.network import NetworkConfig
from flowmp.models.registry import shipped_checkpoint_dir
from flowmp.models.requests import GuidanceWeights, Solver

from .conftest import ROOT, tiny_card

SHIPPED = sorted(shipped_checkpoint_dir().glob("*.json"))
TEACHERS = sorted((shipped_checkpoint_dir() / "teachers").glob("*.json"))  # shipped, not served
STUDIES = sorted((ROOT / "bench" / "checkpoints").glob("*.json"))


def test_the_cards_are_all_there():
    assert len(SHIPPED) == 9 and len(STUDIES) == 31   # 7 point-robot cards, the two Panda cards
    assert [p.stem for p in TEACHERS] == ["point_mass_2d-dense2d"]  # the distilled dense2d card's teacher
    assert read_card(shipped_checkpoint_dir() / "point_mass_2d-dense2d.json").distillation.teacher_sha256 == \
        read_card(TEACHERS[0]).sha256


def _contains(written, original, key=""):
    """Every key of `original` is in `written` with the same value (written may add defaults)."""
    if isinstance(original, dict):
        assert isinstance(written, dict), key
        for k, v in original.items():
            assert k in written, f"{key}.{k} lost"
            _contains(written[k], v, f"{key}.{k}")
    else:
        assert written == original or (original != original and written != written), key  # nan == nan here


@pytest.mark.parametrize("path", SHIPPED + TEACHERS + STUDIES, ids=lambda p: f"{p.parent.parent.name}/{p.stem}")
def test_every_card_loads_unchanged_and_round_trips(path: Path):
    original = json.loads(path.read_text())
    card = read_card(path)
    assert card.id == original["id"] == path.stem and card.sha256 == original["sha256"]
    assert card.recommended.solver is Solver(original["recommended"]["solver"])
    assert card.recommended.guidance.collision == original["recommended"]["guidance"]["collision"]
    written = card_to_json(card)
    _contains(written, original)  # the JSON keeps its shape: nothing lost or changed
    assert card_from_json(json.loads(json.dumps(written)), str(path)) == card


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_checkpoints_load_with_their_typed_card(path: Path):
    model = load_checkpoint(path)
    assert model.card == read_card(path) and model.horizon == model.card.network.horizon == 64
    assert model.card.objective == "flow_matching" and model.normalisation.lower.shape == (model.card.network.dof,)


def test_card_json_card_is_the_same_card(tmp_path):
    card = replace(tiny_card(NetworkConfig(dof=2, horizon=32, base_channels=8), "round_trip", scene="simple2d",
                             note="a note"), weights="round_trip.safetensors", sha256="ab" * 32)
    path = tmp_path / "round_trip.json"
    write_card(path, card)
    assert read_card(path) == card
    assert "diffusion" not in json.loads(path.read_text())  # empty optional fields stay out of the JSON
    assert read_card(path) != replace(card, recommended=replace(card.recommended, steps=5))


def _broken(tmp_path, change) -> Path:
    data = json.loads(next(p for p in SHIPPED if p.stem.startswith("point_mass_2d")).read_text())  # a 2-D card
    change(data)
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("change, key", [
    (lambda d: d.pop("robot"), "missing key 'robot'"),
    (lambda d: d.pop("sha256"), "missing key 'sha256'"),
    (lambda d: d["recommended"].pop("solver"), "missing key 'recommended.solver'"),
    (lambda d: d["network"].pop("dof"), "missing key 'network.dof'"),
    (lambda d: d["training"].pop("val_loss"), "missing key 'training.val_loss'"),
    (lambda d: d.update(colour="blue"), "unknown key 'colour'"),
    (lambda d: d["recommended"]["guidance"].update(gravity=1.0), "unknown key 'recommended.guidance.gravity'"),
    (lambda d: d["normalisation"].update(offset=[0.0, 0.0]), "unknown key 'normalisation.offset'"),
    (lambda d: d["dataset"].update(rows=3), "unknown key 'dataset.rows'"),
    (lambda d: d["recommended"].update(steps="30"), "recommended.steps"),
    (lambda d: d["recommended"].update(steps=True), "recommended.steps"),
    (lambda d: d["recommended"].update(solver="leapfrog"), "recommended.solver"),
    (lambda d: d.update(objective="ddpm"), "diffusion"),
    (lambda d: d.update(path="spiral"), "path: unknown probability path 'spiral'"),
    (lambda d: d["normalisation"].update(lower=[-1.0]), "normalisation: needs 2 values"),
])
def test_a_bad_card_names_the_key_and_the_file(tmp_path, change, key):
    path = _broken(tmp_path, change)
    with pytest.raises(CheckpointError) as err:
        read_card(path)
    assert key in str(err.value) and str(path) in str(err.value)


def test_unreadable_card_is_a_checkpoint_error(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(CheckpointError, match="x.json"):
        read_card(path)


def test_the_recommendation_is_the_one_source_of_defaults():
    # no collision weight without a card: the sampler's weights come from the recommendation
    with pytest.raises(TypeError):
        GuidanceWeights()
    assert (UNCALIBRATED.solver, UNCALIBRATED.steps, UNCALIBRATED.polish_iterations) == (Solver.RK4, 30, 30)
    with pytest.raises(ValueError, match="steps"):
        replace(UNCALIBRATED, steps=0)
    assert isinstance(read_card(SHIPPED[0]), ModelCard)
