"""Procedural Panda scenes with picking queries (models/panda_scenes.py, ARCHITECTURE.md §6): every
family, three seeds each, re-checked here with a fresh Coal checker and Coal's own distances."""
from __future__ import annotations

from functools import lru_cache

import coal
import numpy as np
import pinocchio as pin
import pytest
import torch

from flowmp.models import panda_scenes
from flowmp.models.panda import panda_model
from flowmp.models.panda_collision import PandaCollisionChecker, world_objects
from flowmp.models.panda_ik import IKResult
from flowmp.models.panda_scenes import (FAMILIES, SHIPPED, PandaSceneError, PandaSceneInstance, intersects_base,
                                        sample_panda_scene)
from flowmp.models.scenes import Box, ObstacleTensors, Sphere, load_scene, signed_distance

SEEDS = (0, 1, 2)
CASES = [(family, seed) for family in FAMILIES for seed in SEEDS] + [(name, seed) for name in SHIPPED for seed in SEEDS[:2]]
HAND_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


@lru_cache(maxsize=None)
def instance(family: str, seed: int) -> PandaSceneInstance:
    return sample_panda_scene(family, seed)


def hand_to_obstacles(q, obstacles) -> np.ndarray:
    """Coal distance from the hand and fingers at q to each obstacle's own Coal shape."""
    panda = panda_model()
    model, geometry = panda.model, panda.solid_model
    data, gdata = model.createData(), geometry.createData()
    pin.updateGeometryPlacements(model, data, geometry, gdata, np.asarray(q, dtype=np.float64))
    hand = [(obj.geometry, coal.Transform3s(gdata.oMg[k].rotation, gdata.oMg[k].translation))
            for k, obj in enumerate(geometry.geometryObjects) if model.frames[obj.parentFrame].name in HAND_LINKS]
    assert len(hand) == 9
    out = []
    for o in obstacles:
        placement = coal.Transform3s(np.eye(3), np.asarray(o.center, dtype=np.float64))
        out.append(min(coal.distance(g, t, o.coal_shape(3), placement, coal.DistanceRequest(), coal.DistanceResult())
                       for g, t in hand))
    return np.array(out)


def base_region_points() -> torch.Tensor:
    """Points filling the base's volume (radius 0.15 about z, from 1 m below to 0.3 m high), 1 cm apart."""
    x, y, z = np.meshgrid(np.arange(-0.15, 0.151, 0.01), np.arange(-0.15, 0.151, 0.01), np.arange(-1.0, 0.301, 0.01))
    points = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    return torch.tensor(points[np.hypot(points[:, 0], points[:, 1]) <= 0.15])


@pytest.mark.parametrize("family, seed", CASES)
def test_a_scene_instance_is_a_valid_picking_query(family, seed):
    inst = instance(family, seed)
    query, panda = inst.query, panda_model()
    assert inst.family == family and inst.seed == seed and inst.attempts >= 1
    assert len(inst.obstacles) >= 2 and all(isinstance(o, (Sphere, Box)) for o in inst.obstacles)
    # start and goal: within the limits, collision-free for a fresh Coal checker, 1.5 rad apart (max-norm)
    both = np.stack([query.start, query.goal])
    assert np.all(both >= panda.lower) and np.all(both <= panda.upper)
    checker = PandaCollisionChecker(world_objects(inst.obstacles))
    assert not checker.configurations_in_collision(both).any()
    assert np.abs(query.start - query.goal).max() >= 1.5
    # the goal is the recorded hand pose, and the hand is within 10 cm of the target object's surface
    data = panda.model.createData()
    pin.framesForwardKinematics(panda.model, data, query.goal)
    hand = data.oMf[panda.model.getFrameId("panda_hand")]
    x, y, z, w = query.goal_orientation
    target_rotation = pin.Quaternion(w, x, y, z).normalized().matrix()
    assert np.linalg.norm(hand.translation - query.goal_position) <= 1e-3
    assert np.linalg.norm(pin.log3(hand.rotation.T @ target_rotation)) <= 1e-2
    assert hand.rotation[:, 2] == pytest.approx(query.approach, abs=1e-2)        # the hand points along the approach
    assert query.target and all(0 <= i < len(inst.obstacles) for i in query.target)
    distances = hand_to_obstacles(query.goal, inst.obstacles)
    assert 0.0 < distances[list(query.target)].min() <= 0.10
    # no object reaches into the base's own volume
    tensors = ObstacleTensors.from_obstacles(inst.obstacles, 3, dtype=torch.float64)
    assert signed_distance(base_region_points(), tensors).min() > 0.0
    assert not any(intersects_base(o) for o in inst.obstacles)


@pytest.mark.parametrize("family", FAMILIES)
def test_an_instance_is_deterministic_for_its_seed(family):
    first, again = instance(family, 0), sample_panda_scene(family, 0)
    assert first.obstacles == again.obstacles and first.query.target == again.query.target
    for name in ("start", "goal", "goal_position", "goal_orientation", "approach"):
        assert np.array_equal(getattr(first.query, name), getattr(again.query, name))
    assert instance(family, 1).obstacles != first.obstacles


def test_families_differ_and_unknown_names_are_refused():
    assert set(FAMILIES) == {"table_top", "shelf", "cage", "spheres"}
    assert instance("shelf", 0).obstacles != instance("cage", 0).obstacles
    with pytest.raises(ValueError, match="unknown Panda scene family"):
        sample_panda_scene("kitchen", 0)


def test_a_shipped_scene_keeps_its_obstacles_and_draws_its_queries():
    """spheres3d as a Panda scene: the shipped file's objects, unturned, for every seed; the
    picking query (target, start, goal) differs by seed."""
    shipped = tuple(load_scene("spheres3d").obstacles)
    first, second = instance("spheres3d", 0), instance("spheres3d", 1)
    assert first.obstacles == shipped and second.obstacles == shipped
    assert not np.array_equal(first.query.start, second.query.start)


def test_a_family_that_cannot_produce_an_instance_says_so(monkeypatch):
    def no_solution(*args, **kwargs):
        empty = np.zeros(0)
        return IKResult(np.zeros((0, 7)), empty, empty, empty, 64, 100, 0, 0, 0.0)

    monkeypatch.setattr(panda_scenes, "solve_ik", no_solution)
    with pytest.raises(PandaSceneError, match="no valid 'table_top' instance for seed 3 in 4 attempts"):
        sample_panda_scene("table_top", 3, attempts=4)


def test_the_base_region_rule():
    assert intersects_base(Sphere((0.2, 0.0, 0.1), 0.06))            # reaches 0.14 from the axis
    assert not intersects_base(Sphere((0.2, 0.0, 0.1), 0.04))
    assert not intersects_base(Sphere((0.0, 0.0, 0.4), 0.09))        # above 0.3 m
    assert intersects_base(Box((0.5, 0.0, -0.2), (0.8, 1.0, 0.04)))  # a table slab under the base
    assert not intersects_base(Box((0.5, 0.0, -0.2), (0.6, 1.0, 0.04)))
    assert not intersects_base(Box((0.0, 0.0, 0.6), (0.4, 0.4, 0.2)))
