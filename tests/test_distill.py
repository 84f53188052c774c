"""Distillation (models.distill): the teacher's pairs are its inpainted samples, drawn
reproducibly; the student's one Euler step lands nearer the teacher's several-step answer than
the teacher's own one step; its card says how it was made and round-trips."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from flowmp.models.card import read_card
from flowmp.models.distill import STUDENT_TRAINING, DistillConfig, distill, distillation_contexts, student_card, teacher_pairs
from flowmp.models.field.checkpoint import load_checkpoint, save_checkpoint
from flowmp.models.field.path import get_path
from flowmp.models.field.training import TrainConfig, prepare_data, train_field
from flowmp.models.registry import ModelRegistry
from flowmp.models.card import Recommendation
from flowmp.models.requests import GuidanceWeights, Solver
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene

from .conftest import tiny_card
from .test_training import tiny_expert_arrays


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """A tiny field trained briefly on tiny expert splines: curved enough that its 4 Euler steps
    land well away from its one step."""
    robot = get_robot("point_mass_2d")
    q, qd, qdd, ctx = tiny_expert_arrays()
    config = TrainConfig(steps=150, batch_size=32, learning_rate=2e-3, validate_every=150, base_channels=8,
                         channel_mults=(1, 2), validation_fraction=0.2)
    outcome = train_field(robot, prepare_data(robot, q, qd, qdd, ctx, config), get_path("linear"), config,
                          horizon=32, progress=False)
    card = tiny_card(outcome.network.config, "teacher", outcome.normalisation, outcome.metrics, scene="simple2d",
                     recommended=Recommendation(solver=Solver.EULER, steps=4, polish_iterations=10,
                                                guidance=GuidanceWeights(collision=0.0), chosen_by="a test"))
    return load_checkpoint(save_checkpoint(tmp_path_factory.mktemp("teacher"), outcome.network, card))


def test_contexts_lie_in_the_scenes_free_space(teacher):
    starts, goals = distillation_contexts(teacher, 20, seed=3)
    assert starts.shape == goals.shape == (20, 2)
    assert (np.linalg.norm(starts - goals, axis=1) >= 1.0).all()
    scene = load_scene("simple2d")
    from flowmp.models.queries import free_mask
    assert free_mask(np.concatenate([starts, goals]), tuple(scene.obstacles), 2, 0.0).all()


def test_teacher_pairs_are_inpainted_and_reproducible(teacher):
    starts, goals = distillation_contexts(teacher, 6, seed=1)
    a = teacher_pairs(teacher, starts, goals, 3, Solver.EULER, 4, seed=5, progress=False)
    b = teacher_pairs(teacher, starts, goals, 3, Solver.EULER, 4, seed=5, progress=False)
    assert a.noise.shape == a.data.shape == (18, 6, 32) and a.cond.shape == (18, 4)
    assert torch.equal(a.noise, b.noise) and torch.equal(a.data, b.data)
    norm = teacher.normalisation
    start_n = norm.normalise_positions(torch.as_tensor(starts, dtype=torch.float32)).repeat_interleave(3, 0)
    goal_n = norm.normalise_positions(torch.as_tensor(goals, dtype=torch.float32)).repeat_interleave(3, 0)
    assert torch.allclose(a.data[:, :2, 0], start_n) and torch.allclose(a.data[:, :2, -1], goal_n)
    assert a.data[:, 2:, [0, -1]].abs().max() < 1e-6  # rest at both ends
    assert list(a.context) == [i for i in range(6) for _ in range(3)]
    # the integration moved the states: the pairs are not the noise itself
    assert (a.data[:, :, 1:-1] - a.noise[:, :, 1:-1]).abs().mean() > 0.1
    # its several steps land away from its one step (what the student is to close)
    one = teacher_pairs(teacher, starts, goals, 3, Solver.EULER, 1, seed=5, progress=False)
    assert (one.data - a.data).pow(2).mean() > 0.01


def one_step_error(network, pairs) -> float:
    with torch.no_grad():
        x1 = pairs.noise + network(pairs.noise, torch.zeros(len(pairs.noise)), pairs.cond)
    return float((x1 - pairs.data)[:, :, 1:-1].pow(2).mean())


def test_student_one_step_lands_nearer_the_teachers_answer(teacher, tmp_path):
    training = replace(STUDENT_TRAINING, steps=200, batch_size=32, learning_rate=2e-3, validate_every=50,
                       validation_fraction=0.25)
    config = DistillConfig(contexts=48, per_context=4, seed=0, training=training)
    outcome = distill(teacher, config, progress=False)
    # queries and noise the student never saw
    starts, goals = distillation_contexts(teacher, 16, seed=99)
    pairs = teacher_pairs(teacher, starts, goals, 4, Solver.EULER, 4, seed=99, progress=False)
    before, after = one_step_error(teacher.network, pairs), one_step_error(outcome.training.network, pairs)
    assert after < 0.7 * before, (before, after)
    record = outcome.record
    assert (record.teacher, record.teacher_solver, record.teacher_steps, record.pairs) == ("teacher", "euler", 4, 192)
    assert record.teacher_sha256 == teacher.sha256

    card = student_card(teacher.card, outcome, "student", "flowmp distill teacher.json")
    path = save_checkpoint(tmp_path, outcome.training.network, card)
    loaded = read_card(path)
    assert loaded == replace(card, weights="student.safetensors", sha256=loaded.sha256)
    assert loaded.distillation == record and loaded.recommended.chosen_by.startswith("default")
    assert loaded.normalisation == teacher.card.normalisation and loaded.scene == "simple2d"
    assert "student" in ModelRegistry.from_directory(tmp_path, device="cpu").models


def test_distillation_refuses_what_it_cannot_couple(teacher):
    higher_order = replace(teacher, card=replace(teacher.card, path="quadratic"))
    with pytest.raises(ValueError, match="linear path"):
        teacher_pairs(higher_order, np.zeros((1, 2)), np.ones((1, 2)), 1, Solver.EULER, 1, 0, progress=False)


def test_the_cli_writes_a_student_card_and_refuses_bad_settings(tiny_checkpoints, tmp_path, capsys):
    from flowmp.service.cli import main

    teacher_card = next(tiny_checkpoints.glob("*.json"))
    assert main(["distill", str(teacher_card), "--anchor-fraction", "2", "--out", str(tmp_path)]) == 2
    assert "anchor_fraction" in capsys.readouterr().err and not list(tmp_path.iterdir())
    assert main(["distill", str(teacher_card), "--validate-every", "0", "--out", str(tmp_path)]) == 2
    assert "validate_every" in capsys.readouterr().err
    # the defaults (the teacher's id, its folder) would overwrite it: refused
    assert main(["distill", str(teacher_card), "--out", str(teacher_card.parent)]) == 2
    assert "overwrite its teacher" in capsys.readouterr().err
    assert main(["distill", str(teacher_card), "--contexts", "4", "--per-context", "2", "--steps", "40",
                 "--validate-every", "20", "--id", "student", "--out", str(tmp_path), "--quiet"]) == 0
    card = read_card(tmp_path / "student.json")
    assert card.distillation.pairs == 8 and card.distillation.teacher == read_card(teacher_card).id
    assert card.training.config.steps == 40 and card.training.config.learning_rate == STUDENT_TRAINING.learning_rate
    assert card.training.command.startswith("flowmp distill")
