"""Validate once (models.resolve): a plan request is checked against its robot, scene and model
in one place, every open option comes from the card, scene names are never file paths, and
the planner runs the resolved request as it is."""
from __future__ import annotations

import builtins
import io
import math
from dataclasses import replace

import numpy as np
import pytest

from flowmp.models import scenes
from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.planner import plan_resolved
from flowmp.models.metrics import normalised_jerk
from flowmp.models.requests import (FallbackMode, Guidance, Limits, PlanRequest, PlanStatus, RankingWeights, ReturnMode,
                                    Solver, StageTimings)
from flowmp.models.resolve import PlanInputError, resolve_request
from flowmp.models.robots import UnknownRobotError
from flowmp.models.scenes import Box, Sphere, UnknownSceneError, load_scene, scene_names

from .conftest import write_tiny_checkpoint


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return load_checkpoint(write_tiny_checkpoint(tmp_path_factory.mktemp("resolve")))


def request(**kw) -> PlanRequest:
    base = dict(robot="point_mass_2d", start=(-0.8, -0.8), goal=(0.8, 0.75), scene="simple2d", num_trajectories=4,
                seed=3)
    return PlanRequest(**{**base, **kw})


def test_open_options_come_from_the_card(tiny_model):
    rec = tiny_model.card.recommended
    resolved = resolve_request(request(), tiny_model)
    chosen = (resolved.solver, resolved.steps, resolved.polish_iterations)
    assert chosen == (rec.solver, rec.steps, rec.polish_iterations) == (Solver.EULER, 4, 30)
    assert resolved.guidance == rec.guidance and resolved.seed == 3 and resolved.deadline.at is None
    asked = resolve_request(request(solver=Solver.RK4, steps=7, polish_iterations=0, guidance=Guidance(collision=0.2),
                                    seed=None, timeout_s=5.0), tiny_model)
    assert (asked.solver, asked.steps, asked.polish_iterations) == (Solver.RK4, 7, 0)
    assert asked.guidance == replace(rec.guidance, collision=0.2)
    assert isinstance(asked.seed, int) and asked.deadline.at is not None


def test_a_cards_guidance_start_holds_at_its_own_setting_only(tiny_model):
    """The card's start fraction was chosen for its solver and steps (calibration); another
    setting gets sampler.guidance_start's: 0.25, or 0 where no evaluation reaches 0.25."""
    from flowmp.models.resolve import guidance_weights

    one_step = replace(tiny_model.card.recommended, solver=Solver.EULER, steps=1,
                       guidance=replace(tiny_model.card.recommended.guidance, start_fraction=0.0))
    two_midpoint = replace(one_step, solver=Solver.MIDPOINT, steps=2,
                           guidance=replace(one_step.guidance, start_fraction=0.25))
    none = Guidance()
    assert guidance_weights(one_step, none, Solver.EULER, 1).start_fraction == 0.0
    assert guidance_weights(one_step, none).start_fraction == 0.0  # no setting given: the card's own
    assert guidance_weights(one_step, none, Solver.RK4, 30).start_fraction == 0.25
    assert guidance_weights(two_midpoint, none, Solver.EULER, 1).start_fraction == 0.0
    assert guidance_weights(two_midpoint, none, Solver.EULER, 2).start_fraction == 0.25
    assert guidance_weights(one_step, Guidance(start_fraction=0.6), Solver.RK4, 30).start_fraction == 0.6
    assert guidance_weights(two_midpoint, Guidance(start_fraction=0.6), Solver.EULER, 1).start_fraction == 0.6
    # through resolve_request: the tiny card recommends Euler x 4 from 0.25
    assert resolve_request(request(steps=1), tiny_model).guidance.start_fraction == 0.0
    assert resolve_request(request(), tiny_model).guidance.start_fraction == 0.25


def test_scene_and_request_obstacles_are_resolved_together(tiny_model):
    extra = Sphere((0.0, 0.0), 0.1)
    resolved = resolve_request(request(obstacles=(extra,)), tiny_model)
    assert resolved.obstacles == load_scene("simple2d").obstacles + (extra,)
    assert resolved.start.dtype == np.float64 and resolved.start.tolist() == [-0.8, -0.8]
    limits = resolve_request(request(limits=Limits(velocity_scale=0.5)), tiny_model).limits
    assert np.array_equal(limits.velocity, 0.5 * resolved.robot.max_velocity)


@pytest.mark.parametrize("change, field", [
    ({"start": (0.0, 0.0, 0.0)}, "start"),
    ({"goal": (0.5,)}, "goal"),
    ({"start": (math.nan, 0.0)}, "start"),
    ({"goal": (0.0, math.inf)}, "goal"),
    ({"scene": "spheres3d"}, "scene"),
    ({"obstacles": (Sphere((0.0, 0.0, 0.0), 0.1),)}, "obstacles[0].center"),
    ({"obstacles": (Sphere((0.5, 0.5), 0.1), Box((0.0, 0.0), (0.1,)))}, "obstacles[1].size"),
    ({"limits": Limits(max_velocity=(1.0, 1.0, 1.0))}, "limits.max_velocity"),
    ({"limits": Limits(max_jerk=(1.0, -1.0))}, "limits.max_jerk"),
    ({"robot": "point_mass_3d", "scene": None, "start": (0.0,) * 3, "goal": (0.5,) * 3}, "model"),
])
def test_input_errors_name_the_field(tiny_model, change, field):
    with pytest.raises(PlanInputError) as err:
        resolve_request(request(**change), tiny_model)
    assert err.value.field == field and err.value.reason


def test_unknown_robot_and_scene_are_lookup_errors(tiny_model):
    with pytest.raises(UnknownRobotError):
        resolve_request(request(robot="unicycle"), tiny_model)
    with pytest.raises(UnknownSceneError):
        resolve_request(request(scene="atlantis"), tiny_model)


@pytest.mark.parametrize("name", ["./dense2d", "../x", "/etc/passwd", "dense2d.json", "data/scenes/dense2d", ""])
def test_scene_names_are_names_never_paths(monkeypatch, tiny_model, name):
    scene_names()  # the shipped names are listed once, up front

    def no_files(*args, **kwargs):
        raise AssertionError("the file system was touched")

    monkeypatch.setattr(builtins, "open", no_files)
    monkeypatch.setattr(io, "open", no_files)  # pathlib reads through io.open
    monkeypatch.setattr(scenes.resources, "files", no_files)
    with pytest.raises(UnknownSceneError):
        load_scene(name)
    with pytest.raises(UnknownSceneError):
        resolve_request(request(scene=name), tiny_model)
    # the guard is real: reading a scene that is not cached yet does reach it
    monkeypatch.setattr(scenes, "_read_scene", scenes._read_scene.__wrapped__)
    with pytest.raises(AssertionError, match="file system"):
        load_scene("maze2d")


def test_a_scene_is_read_once(monkeypatch, tiny_model):
    reads = []
    parse = scenes.scene_from_dict
    monkeypatch.setattr(scenes, "scene_from_dict", lambda d: reads.append(d["name"]) or parse(d))
    scenes._read_scene.cache_clear()
    try:
        for _ in range(3):
            plan_resolved(resolve_request(request(scene="dense2d", steps=1, polish_iterations=0,
                                                  fallback=FallbackMode.NEVER), tiny_model))
    finally:
        scenes._read_scene.cache_clear()
    assert reads == ["dense2d"]


def test_the_planner_runs_the_resolved_request_as_it_is(tiny_model):
    resolved = resolve_request(request(steps=2, polish_iterations=5), tiny_model)
    # an option changed after resolution is used, not checked or re-derived from the request
    result = plan_resolved(replace(resolved, num_trajectories=3, length=20, fallback=FallbackMode.NEVER))
    assert result.num_sampled == 3 and all(t.q.shape == (20, 2) for t in result.trajectories)
    timing = result.timing_ms
    assert isinstance(timing, StageTimings)
    assert timing.sampling > 0 and timing.polish > 0 and timing.verification > 0
    assert timing.sampling + timing.polish + timing.verification <= timing.total
    blocked = plan_resolved(replace(resolved, obstacles=(Sphere((-0.8, -0.8), 0.05),)))
    assert blocked.status is PlanStatus.START_IN_COLLISION and blocked.timing_ms.sampling == 0.0


@pytest.mark.parametrize("field,value", [("num_trajectories", 0), ("length", 1), ("steps", 0),
                                         ("polish_iterations", -1), ("min_valid", -5), ("duration", -1.0),
                                         ("timeout_s", 0.0), ("duration", float("nan"))])
def test_in_process_requests_get_the_ranges_of_the_wire(tiny_model, field, value):
    with pytest.raises(PlanInputError) as raised:
        resolve_request(request(**{field: value}), tiny_model)
    assert raised.value.field == field


@pytest.mark.parametrize("weights", [RankingWeights(duration=-1.0), RankingWeights(jerk=float("nan")),
                                     RankingWeights(length=float("inf"))])
def test_ranking_weights_are_checked(tiny_model, weights):
    with pytest.raises(PlanInputError) as raised:
        resolve_request(request(ranking=weights), tiny_model)
    assert raised.value.field.startswith("ranking.")


def test_ranking_by_duration_puts_the_fastest_valid_first(tiny_model):
    result = plan_resolved(resolve_request(request(ranking=RankingWeights(duration=1.0, length=0.0, jerk=0.0),
                                                   return_mode=ReturnMode.VALID, num_trajectories=8), tiny_model))
    durations = [t.duration for t in result.trajectories]
    assert len(durations) >= 2 and durations == sorted(durations)
    by_jerk = plan_resolved(resolve_request(request(ranking=RankingWeights(duration=0.0, length=0.0, jerk=1.0),
                                                    return_mode=ReturnMode.VALID, num_trajectories=8), tiny_model))
    jerks = [normalised_jerk(t.t, t.q, t.qddd)[0] for t in by_jerk.trajectories]
    assert jerks == sorted(jerks) and [t.cost for t in by_jerk.trajectories] == pytest.approx(jerks)
