"""Obstacle types in MoveIt's vocabulary (ARCHITECTURE.md §6): spheres, boxes with an orientation
and cylinders. Their torch signed distance held to Coal and its gradient to finite differences,
the Coal checker on oriented shapes, OMPL's state checker held to torch, the Panda's world
objects, scene JSON, and the 3-D pipeline end to end with a tiny network."""
from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
import torch

from flowmp.models.baselines.ompl_rrt import StateChecker
from flowmp.models.card import Recommendation
from flowmp.models.requests import GuidanceWeights, Solver
from flowmp.models.collision import CollisionChecker
from flowmp.models.field.checkpoint import LoadedModel
from flowmp.models.field.network import NetworkConfig, TemporalUNet
from flowmp.models.oriented import Cylinder, quaternion_matrix, unit_quaternion
from flowmp.models.panda_collision import WorldBox, WorldCylinder, WorldSphere, world_objects
from flowmp.models.planner import plan
from flowmp.models.requests import PlanRequest, ReturnMode
from flowmp.models.robots import get_robot
from flowmp.models.scenes import (Box, ObstacleTensors, SceneFormatError, Sphere, _differentiable_signed_distance,
                                  obstacle_from_dict, signed_distance, signed_distance_with_gradient)

from .conftest import tiny_card

ROBOT3 = get_robot("point_mass_3d")
RNG_SEED = 7


def random_quaternion(rng) -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    return tuple(q / np.linalg.norm(q))


def random_shapes(rng, count: int = 3) -> dict[str, list]:
    """A few of each kind at random centres, sizes and orientations."""
    centre = lambda: tuple(rng.uniform(-0.5, 0.5, 3))
    return {
        "sphere": [Sphere(centre(), float(rng.uniform(0.05, 0.3))) for _ in range(count)],
        "box": [Box(centre(), tuple(rng.uniform(0.05, 0.6, 3)), random_quaternion(rng)) for _ in range(count)],
        "cylinder": [Cylinder(centre(), float(rng.uniform(0.05, 0.3)), float(rng.uniform(0.05, 0.8)),
                              random_quaternion(rng)) for _ in range(count)],
    }


def points_around(shape, rng, count: int) -> np.ndarray:
    """Points in the shape's own frame, in 1.3 times its box: a quarter to a half inside it."""
    if isinstance(shape, Sphere):
        half, rotation = np.full(3, shape.radius), np.eye(3)
    elif isinstance(shape, Cylinder):
        half, rotation = np.array([shape.radius, shape.radius, 0.5 * shape.length]), shape.rotation()
    else:
        half, rotation = 0.5 * np.asarray(shape.size), shape.rotation()
    return np.asarray(shape.center) + (rng.uniform(-1.3, 1.3, (count, 3)) * half) @ rotation.T


def coal_distance(shape, points: np.ndarray) -> np.ndarray:
    """coal.distance between the shape and a zero-radius sphere at each point."""
    geometry, placement = shape.coal_shape(3), shape.coal_placement(3)
    point, request, result = coal.Sphere(0.0), coal.DistanceRequest(), coal.DistanceResult()
    out = np.empty(len(points))
    for i, p in enumerate(points):
        result.clear()
        out[i] = coal.distance(point, coal.Transform3s(np.eye(3), p), geometry, placement, request, result)
    return out


def torch_distance(shapes, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tensors = ObstacleTensors.from_obstacles(shapes, 3, dtype=torch.float64)
    p = torch.from_numpy(points)
    d, g = signed_distance_with_gradient(p, tensors)
    return signed_distance(p, tensors).numpy(), d.numpy(), g.numpy()


# --- quaternions --------------------------------------------------------------------------

def test_quaternions_are_ros_ordered_normalised_or_refused():
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(20):
        x, y, z, w = random_quaternion(rng)
        # Pinocchio / Eigen take (w, x, y, z)
        np.testing.assert_allclose(quaternion_matrix((x, y, z, w)), pin.Quaternion(w, x, y, z).matrix(), atol=1e-12)
    s = np.sin(np.pi / 4)
    np.testing.assert_allclose(quaternion_matrix((0, 0, s, s)), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.linalg.norm(unit_quaternion((0, 0, 0, 1.0009))) == pytest.approx(1.0, abs=1e-15)
    for bad in ((0, 0, 0, 0), (0, 0, 0, 1.01), (0, 0, 1), (0, 0, 0, 1, 0), (np.nan, 0, 0, 1)):
        with pytest.raises(ValueError):
            unit_quaternion(bad)


# --- torch signed distance against Coal ----------------------------------------------------

@pytest.mark.parametrize("kind", ["sphere", "box", "cylinder"])
def test_signed_distance_matches_coal(kind):
    rng = np.random.default_rng(RNG_SEED)
    inside_total = 0
    for shape in random_shapes(rng)[kind]:
        points = points_around(shape, rng, 150)
        expected = coal_distance(shape, points)
        d, d_grad, g = torch_distance([shape], points)
        np.testing.assert_array_equal(d, d_grad)
        outside = expected > 1e-9
        np.testing.assert_allclose(d[outside], expected[outside], atol=1e-6)
        inside = expected < -1e-9
        assert np.all(d[inside] < 0)
        inside_total += int(inside.sum())
        if kind != "cylinder":  # Coal's depth is exact for spheres and boxes, oriented ones too
            np.testing.assert_allclose(d[inside], expected[inside], atol=1e-6)
        else:
            # Coal reports the radial depth inside a cylinder (and on a cap), not the nearer cap's:
            # the sign above; the depth is never more than Coal's; and the surface point the
            # gradient names is on the surface: a step of 1e-4 beyond it is that far outside
            assert np.all(-d[inside] <= -expected[inside] + 1e-9)
            beyond = points[inside] + (1e-4 - d[inside, None]) * g[inside]
            np.testing.assert_allclose(coal_distance(shape, beyond), 1e-4, atol=1e-9)
    assert inside_total > 100


@pytest.mark.parametrize("dim", [2, 3])
def test_the_in_place_distance_is_the_differentiable_one(dim):
    # signed_distance works in place unless autograd needs the graph; both give the same numbers,
    # inside the obstacles and out
    rng = np.random.default_rng(5)
    obstacles = tuple(Sphere(tuple(rng.uniform(-0.5, 0.5, dim)), float(rng.uniform(0.05, 0.2))) for _ in range(4)) + \
        tuple(Box(tuple(rng.uniform(-0.5, 0.5, dim)), tuple(rng.uniform(0.1, 0.4, dim))) for _ in range(4))
    tensors = ObstacleTensors.from_obstacles(obstacles, dim, dtype=torch.float64)
    points = torch.as_tensor(rng.uniform(-0.7, 0.7, (40, 30, dim)))
    fast, reference = signed_distance(points, tensors), _differentiable_signed_distance(points, tensors)
    assert (fast < 0).sum() >= 20 and (fast > 0).sum() >= 20
    torch.testing.assert_close(fast, reference, atol=1e-11, rtol=0)
    traced = points.clone().requires_grad_(True)
    torch.testing.assert_close(signed_distance(traced, tensors).detach(), reference, atol=0, rtol=0)
    # the analytic gradient's own form works in place too: it refuses a graph instead of breaking it
    with pytest.raises(ValueError, match="analytic"):
        signed_distance_with_gradient(traced, tensors)
    torch.testing.assert_close(signed_distance_with_gradient(points, tensors)[0], reference, atol=1e-11, rtol=0)
    # obstacles that need a gradient take the differentiable form too
    moving = ObstacleTensors.from_obstacles(obstacles, dim, dtype=torch.float64)
    moving.sphere_centers.requires_grad_(True)
    signed_distance(points, moving).sum().backward()
    assert moving.sphere_centers.grad is not None and moving.sphere_centers.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="analytic"):
        signed_distance_with_gradient(points, moving)


def test_cylinder_depth_inside_is_the_nearer_of_side_and_caps():
    axis_z = Cylinder((0.0, 0.0, 0.0), 0.2, 1.0)
    d, _, g = torch_distance([axis_z], np.array([[0.0, 0.0, 0.45], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.15, -0.3]]))
    np.testing.assert_allclose(d, [-0.05, -0.1, -0.2, -0.05], atol=1e-12)
    np.testing.assert_allclose(g[[0, 1, 3]], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    assert np.linalg.norm(g[2]) == pytest.approx(1.0)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(RNG_SEED + 1)
    shapes = [s for group in random_shapes(rng, 2).values() for s in group]
    tensors = ObstacleTensors.from_obstacles(shapes, 3, dtype=torch.float64)
    points = rng.uniform(-1.0, 1.0, (400, 3))
    _, grad = signed_distance_with_gradient(torch.from_numpy(points), tensors)

    def fd(h):
        out = np.empty_like(points)
        for i in range(3):
            step = np.zeros(3)
            step[i] = h
            plus = signed_distance(torch.from_numpy(points + step), tensors).numpy()
            minus = signed_distance(torch.from_numpy(points - step), tensors).numpy()
            out[:, i] = (plus - minus) / (2 * h)
        return out

    fine, coarse = fd(1e-6), fd(2e-6)
    smooth = np.abs(fine - coarse).max(axis=1) < 1e-6   # away from ridges (nearest obstacle or face changes)
    assert smooth.mean() > 0.9
    np.testing.assert_allclose(grad.numpy()[smooth], fine[smooth], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(grad.numpy(), axis=1), 1.0, atol=1e-9)


def test_mixed_set_is_the_minimum_and_identity_takes_the_axis_aligned_path():
    rng = np.random.default_rng(RNG_SEED + 2)
    shapes = [s for group in random_shapes(rng).values() for s in group] + [Box((0.6, 0.6, 0.6), (0.2, 0.3, 0.4))]
    points = rng.uniform(-1.0, 1.0, (300, 3))
    together, _, _ = torch_distance(shapes, points)
    one_by_one = np.min([torch_distance([s], points)[0] for s in shapes], axis=0)
    np.testing.assert_allclose(together, one_by_one, atol=1e-12)

    plain = Box((0.1, 0.2, 0.3), (0.4, 0.2, 0.6))
    for identity in ((0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, -1.0)):
        same = Box(plain.center, plain.size, identity)
        assert same.axis_aligned and same.exact_rounded_box
        assert ObstacleTensors.from_obstacles([same], 3).solids is None
    nearly = Box(plain.center, plain.size, unit_quaternion((1e-9, 0.0, 0.0, 1.0)))
    assert ObstacleTensors.from_obstacles([nearly], 3).solids.count == 1
    np.testing.assert_allclose(torch_distance([nearly], points)[0], torch_distance([plain], points)[0], atol=1e-8)
    float32 = signed_distance(torch.from_numpy(points).float(), ObstacleTensors.from_obstacles(shapes, 3))
    np.testing.assert_allclose(float32.numpy(), together, atol=1e-5)


# --- the Coal checker -----------------------------------------------------------------------

TURNED = (0.0, 0.0, np.sin(np.pi / 6), np.cos(np.pi / 6))   # 60 degrees about z
LONG_BOX = dict(center=(0.0, 0.0, 0.0), size=(1.2, 0.1, 0.1))


def line(a, b, n: int = 32) -> np.ndarray:
    return np.linspace(a, b, n)[None]


def test_checker_turns_boxes():
    oriented = CollisionChecker(ROBOT3, [Box(**LONG_BOX, orientation=TURNED)])
    aligned = CollisionChecker(ROBOT3, [Box(**LONG_BOX)])
    u, v = np.array([0.5, np.sqrt(0.75), 0.0]), np.array([-np.sqrt(0.75), 0.5, 0.0])
    across_turned = line(0.4 * u - 0.5 * v, 0.4 * u + 0.5 * v)       # crosses the turned box's axis
    across_aligned = line((0.5, -0.4, 0.0), (0.5, 0.4, 0.0))         # crosses the aligned box's axis
    assert not oriented.check(across_turned).collision_free[0]
    assert aligned.check(across_turned).collision_free[0]
    assert oriented.check(across_aligned).collision_free[0]
    assert not aligned.check(across_aligned).collision_free[0]
    report = oriented.check(np.concatenate([across_turned, across_aligned]))
    assert report.collision_free.tolist() == [False, True] and report.first_collision[0] >= 0
    assert report.min_clearance[0] < 0 < report.min_clearance[1]


def test_checker_verdict_agrees_with_the_analytic_sign():
    rng = np.random.default_rng(RNG_SEED + 3)
    shapes = random_shapes(rng, 2)
    obstacles = shapes["box"] + shapes["cylinder"] + [Cylinder((0.0, 0.0, 0.0), 0.1, 0.5)]
    checker = CollisionChecker(ROBOT3, obstacles)
    points = np.concatenate([points_around(o, rng, 120) for o in obstacles])
    clearance = checker.clearance(points)
    decided = np.abs(clearance) > 1e-6
    hits = checker.points_in_collision(points)
    assert 0.2 < hits.mean() < 0.8
    np.testing.assert_array_equal(hits[decided], clearance[decided] < 0)
    with pytest.raises(ValueError, match="orientation"):
        CollisionChecker(get_robot("point_mass_2d"), [Box((0.0, 0.0), (0.1, 0.1), TURNED)])


# --- what else reads obstacles --------------------------------------------------------------

def test_ompl_state_checker_measures_oriented_shapes_exactly():
    rng = np.random.default_rng(RNG_SEED + 4)
    obstacles = [s for group in random_shapes(rng, 2).values() for s in group] + [Box((0.7, 0.7, 0.7), (0.2, 0.2, 0.2))]
    checker = StateChecker(ROBOT3, obstacles)
    points = rng.uniform(-1.0, 1.0, (500, 3))
    expected = torch_distance(obstacles, points)[0]
    np.testing.assert_allclose(checker.signed_distance(points), expected, atol=1e-12)
    valid = np.array([checker.valid_point(p) for p in points])
    np.testing.assert_array_equal(valid, expected > checker.threshold)
    # the rounded-box forms are conservative: each holds its shape
    for o in obstacles:
        c, h, r = o.rounded_box()
        inside = points[torch_distance([o], points)[0] < 0]
        assert np.all(np.abs(inside - c) <= np.asarray(h) + r + 1e-12)


def test_dimension_errors_name_the_field():
    assert [f for f, _ in Box((0.0, 0.0), (0.1, 0.1), TURNED).dimension_errors(2)] == ["orientation"]
    assert Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1), TURNED).dimension_errors(3) == []
    assert [f for f, _ in Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1), (0, 0, 0, 2.0)).dimension_errors(3)] == ["orientation"]
    assert [f for f, _ in Cylinder((0.0, 0.0, 0.0), 0.1, 0.2).dimension_errors(2)] == ["type"]
    assert [f for f, _ in Cylinder((0.0, 0.0), 0.1, 0.2).dimension_errors(3)] == ["center"]
    with pytest.raises(ValueError):
        ObstacleTensors.from_obstacles([Cylinder((0.0, 0.0), 0.1, 0.2)], 2)


def test_scene_json_round_trip():
    for o in (Box((0.1, 0.2, 0.3), (0.1, 0.2, 0.3), TURNED), Cylinder((0.0, 0.1, 0.2), 0.1, 0.4, TURNED),
              Cylinder((0.0, 0.1, 0.2), 0.1, 0.4), Box((0.1, 0.2), (0.3, 0.4))):
        assert obstacle_from_dict(o.to_dict(), len(o.center)) == o
    assert "orientation" not in Box((0.1, 0.2), (0.3, 0.4)).to_dict()
    near_unit = obstacle_from_dict({"type": "box", "center": [0, 0, 0], "size": [1, 1, 1], "orientation": [0, 0, 0, 1.0005]}, 3)
    assert near_unit.orientation == (0.0, 0.0, 0.0, 1.0)
    for bad in ({"type": "cylinder", "center": [0, 0], "radius": 0.1, "length": 0.2},
                {"type": "cylinder", "center": [0, 0, 0], "radius": 0.1, "length": -0.2},
                {"type": "box", "center": [0, 0, 0], "size": [1, 1, 1], "orientation": [0, 0, 0, 0]}):
        with pytest.raises(SceneFormatError):
            obstacle_from_dict(bad, len(bad["center"]))


def test_panda_world_objects_keep_orientations():
    objects = world_objects([Sphere((0.5, 0.0, 0.3), 0.1), Box((0.4, 0.2, 0.1), (0.1, 0.2, 0.3), TURNED),
                             Box((0.4, 0.2, 0.1), (0.1, 0.2, 0.3)), Cylinder((0.3, -0.3, 0.2), 0.05, 0.4, TURNED)])
    assert [type(o) for o in objects] == [WorldSphere, WorldBox, WorldBox, WorldCylinder]
    assert objects[1].orientation == TURNED and objects[2].orientation == (0.0, 0.0, 0.0, 1.0)
    assert objects[3].radius == 0.05 and objects[3].length == 0.4 and objects[3].orientation == TURNED
    np.testing.assert_allclose(objects[3].placement().rotation, quaternion_matrix(TURNED), atol=1e-12)


# --- the 3-D pipeline ------------------------------------------------------------------------

def test_plan_among_oriented_obstacles_in_3d():
    torch.manual_seed(0)
    config = NetworkConfig(dof=3, base_channels=8, channel_mults=(1, 2))
    card = tiny_card(config, "tiny3d", robot="point_mass_3d",
                     recommended=Recommendation(solver=Solver.EULER, steps=4, polish_iterations=30,
                                                guidance=GuidanceWeights(collision=1.0), chosen_by="a test checkpoint"))
    model = LoadedModel(card, TemporalUNet(config).eval(), torch.device("cpu"))
    obstacles = (Box((0.0, 0.0, 0.0), (1.2, 0.1, 0.6), TURNED), Cylinder((-0.3, 0.4, 0.0), 0.15, 0.8, (np.sin(0.3), 0.0, 0.0, np.cos(0.3))))
    start, goal = (-0.7, -0.5, 0.0), (0.6, 0.6, 0.1)
    result = plan(model, PlanRequest(robot="point_mass_3d", start=start, goal=goal, obstacles=obstacles,
                                     num_trajectories=4, seed=0, return_mode=ReturnMode.ALL))
    assert result.status.value == "SUCCESS", result.status
    checker = CollisionChecker(ROBOT3, obstacles)
    for t in result.trajectories:
        if t.valid:
            points, _, _ = checker.dense_points(t.q[None])
            assert not checker.points_in_collision(points).any()
            assert float(checker.clearance(points).min()) > 0
