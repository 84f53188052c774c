"""The scene's distance grid read by the polish and the smoothing (models.distance_grid):
close to the exact signed distance, the request's own obstacles banded into a copy of it, and
used only where a 2-D problem has many obstacles."""
import threading

import numpy as np
import pytest
import torch

from flowmp.models.deadline import Deadline, PlanInterrupted
from flowmp.models.distance_grid import GRID_BAND, GRID_MIN_OBSTACLES, clearance_field
from flowmp.models.fallback import FallbackSettings
from flowmp.models.polish import PolishConfig
from flowmp.models.robots import get_robot
from flowmp.models.scenes import Box, ObstacleTensors, Sphere, load_scene, random_scene, signed_distance_with_gradient
from flowmp.models.smooth import SmoothConfig
from flowmp.models.worlds import polish_field


def test_grid_follows_the_exact_distance():
    scene = load_scene("dense2d")
    assert len(scene.obstacles) >= GRID_MIN_OBSTACLES
    field = clearance_field(tuple(scene.obstacles), (), 2, (-1.0, -1.0), (1.0, 1.0))
    assert field.grid is not None
    points = torch.rand(4000, 2, generator=torch.Generator().manual_seed(0)) * 2.2 - 1.1
    exact, exact_grad = signed_distance_with_gradient(points, ObstacleTensors.from_obstacles(scene.obstacles, 2))
    sdf, grad = field.distance_with_gradient(points)
    assert (sdf - exact).abs().max() < 3e-3  # ~4.9 mm cells, bilinear
    near = exact.abs() < 0.05  # where the polish acts, the direction is the exact one
    cos = torch.nn.functional.cosine_similarity(grad[near], exact_grad[near])
    assert near.sum() > 100 and cos.median() > 0.99
    assert torch.allclose(field.distance(points), sdf)


def _free_points(scene_tensors, count, seed):
    candidates = torch.rand(2000, 2, generator=torch.Generator().manual_seed(seed)) * 1.8 - 0.9
    free = candidates[signed_distance_with_gradient(candidates, scene_tensors)[0] > 0.15][:count]
    assert len(free) == count
    return free.tolist()


def _holds_the_exact_distance_below_the_band(field, obstacles, seed):
    """Within a few mm of the exact distance where it is below GRID_BAND, and at least about
    GRID_BAND where it is not; the direction the exact one where the polish acts."""
    points = torch.rand(20000, 2, generator=torch.Generator().manual_seed(seed)) * 2.2 - 1.1
    exact, exact_grad = signed_distance_with_gradient(points, ObstacleTensors.from_obstacles(obstacles, 2))
    sdf, grad = field.distance_with_gradient(points)
    near = exact < GRID_BAND
    assert near.sum() > 1000 and (~near).sum() > 1000
    assert (sdf[near] - exact[near]).abs().max() < 4e-3
    assert sdf[~near].min() > GRID_BAND - 4e-3
    acting = exact.abs() < 0.05
    cos = torch.nn.functional.cosine_similarity(grad[acting], exact_grad[acting])
    assert acting.sum() > 100 and cos.median() > 0.99 and torch.quantile(cos, 0.01) > 0.9
    assert torch.allclose(field.distance(points), sdf)


def _nodes_hold_the_exact_distance(field, obstacles):
    """At the grid's own nodes within the band (no interpolation), the banded values are the
    analytic distance and direction, inside the obstacles too."""
    grid = field.grid
    r = grid.resolution
    index = torch.arange(r * r)
    nodes = grid.lower + grid.cell * torch.stack([index // r, index % r], dim=1).float()
    exact, exact_grad = signed_distance_with_gradient(nodes, ObstacleTensors.from_obstacles(obstacles, 2))
    near = exact < GRID_BAND - 0.01
    inside = exact < 0
    assert inside.sum() > 50 and near.sum() > 1000
    assert (grid.packed[near, 0] - exact[near]).abs().max() < 1e-5
    assert (grid.packed[near, 1:] - exact_grad[near]).abs().max() < 1e-4  # float32 directions near a surface


def test_request_obstacles_are_banded_into_a_copy_of_the_scene_grid():
    scene = load_scene("dense2d")
    scene_tensors = ObstacleTensors.from_obstacles(scene.obstacles, 2)
    (ax, ay), (bx, by) = _free_points(scene_tensors, 2, seed=1)
    extra = (Sphere((ax, ay), 0.04), Box((bx, by), (0.05, 0.05)))
    plain = clearance_field(tuple(scene.obstacles), (), 2, (-1.0, -1.0), (1.0, 1.0))
    before = plain.grid.packed.clone()
    field = clearance_field(tuple(scene.obstacles), extra, 2, (-1.0, -1.0), (1.0, 1.0))
    assert field.grid is not None and field.grid is not plain.grid and field.rest.count == 0
    inside = torch.tensor([[ax, ay], [ax + 0.01, ay + 0.01], [bx, by]])
    assert torch.all(field.distance(inside) < 0)
    _holds_the_exact_distance_below_the_band(field, tuple(scene.obstacles) + extra, seed=2)
    _nodes_hold_the_exact_distance(field, tuple(scene.obstacles) + extra)
    # the scene's kept grid is not written into: the next request sees the scene alone
    assert torch.equal(plain.grid.packed, before)
    assert torch.equal(clearance_field(tuple(scene.obstacles), (), 2, (-1.0, -1.0), (1.0, 1.0)).grid.packed, before)


def test_a_novel_scene_of_many_obstacles_gets_a_banded_grid_of_its_own():
    scene = random_scene(2, np.random.default_rng(3), GRID_MIN_OBSTACLES, GRID_MIN_OBSTACLES + 4)
    field = clearance_field((), tuple(scene.obstacles), 2, (-1.0, -1.0), (1.0, 1.0))
    assert field.grid is not None and field.rest.count == 0
    _holds_the_exact_distance_below_the_band(field, tuple(scene.obstacles), seed=4)
    _nodes_hold_the_exact_distance(field, tuple(scene.obstacles))


def test_obstacles_at_or_beyond_the_grids_edge():
    """The grid spans the workspace +- GRID_PAD (1.25 here): an obstacle across its edge is
    written where it overlaps, one wholly beyond is skipped, and neither raises."""
    scene = load_scene("dense2d")
    across = Box((1.25, 0.0), (0.2, 0.3))
    beyond = Sphere((3.0, 3.0), 0.1)
    field = clearance_field(tuple(scene.obstacles), (across, beyond), 2, (-1.0, -1.0), (1.0, 1.0))
    plain = clearance_field(tuple(scene.obstacles), (), 2, (-1.0, -1.0), (1.0, 1.0))
    edge = torch.tensor([[1.2, 0.0], [1.25, 0.1], [1.1, -0.1]])
    exact = signed_distance_with_gradient(edge, ObstacleTensors.from_obstacles((across,), 2))[0]
    assert torch.allclose(field.distance(edge), exact, atol=4e-3) and torch.all(exact < 0.1)
    far = torch.tensor([[1.24, 1.24], [1.24, -1.24], [-0.5, 0.9]])  # the grid's corners: not written into
    assert torch.allclose(field.distance(far), plain.distance(far))


def test_the_band_holds_every_level_the_polish_and_the_smoothing_read():
    """Beyond the band the grid says only 'at least GRID_BAND': every level compared with the
    clearance (beyond the robot's radius) must sit below it, with two cells to spare."""
    field = clearance_field(tuple(load_scene("dense2d").obstacles), (), 2, (-1.0, -1.0), (1.0, 1.0))
    cells = 2 * float(field.grid.cell.max())
    for name in ("point_mass_2d",):
        robot = get_robot(name)
        levels = (PolishConfig(iterations=1).margin, SmoothConfig().keep, SmoothConfig().room,
                  *FallbackSettings.for_robot(robot).polish_margins)
        assert robot.collision_radius + max(levels) + cells < GRID_BAND


def test_few_obstacles_or_3d_stay_analytic():
    few = tuple(Sphere((0.1 * i, 0.0), 0.05) for i in range(GRID_MIN_OBSTACLES - 1))
    assert clearance_field(few, (), 2, (-1.0, -1.0), (1.0, 1.0)).grid is None
    many_3d = tuple(Sphere((0.1 * i, 0.0, 0.0), 0.05) for i in range(2 * GRID_MIN_OBSTACLES))
    field = clearance_field(many_3d, (), 3, (-1.0,) * 3, (1.0,) * 3)
    assert field.grid is None and field.count == len(many_3d)


def test_obstacles_whose_bands_would_cover_too_many_nodes_stay_analytic():
    big = tuple(Box((0.02 * i - 0.4, 0.0), (1.5, 1.5)) for i in range(40))
    scene = load_scene("dense2d")
    field = clearance_field(tuple(scene.obstacles), big, 2, (-1.0, -1.0), (1.0, 1.0))
    assert field.grid is not None and field.rest.count == len(big)
    alone = clearance_field((), big, 2, (-1.0, -1.0), (1.0, 1.0))
    assert alone.grid is None and alone.rest.count == len(big)
    few = big[:2]
    assert clearance_field(tuple(scene.obstacles), few, 2, (-1.0, -1.0), (1.0, 1.0)).rest.count == 0


def test_writing_the_bands_stops_at_the_deadline():
    cancelled = threading.Event()
    cancelled.set()
    scene = load_scene("dense2d")
    extra = (Sphere((0.0, 0.0), 0.05),)
    with pytest.raises(PlanInterrupted):
        clearance_field(tuple(scene.obstacles), extra, 2, (-1.0, -1.0), (1.0, 1.0), deadline=Deadline(cancel=cancelled))
    # the planner's way in: the request's deadline goes through polish_field
    with pytest.raises(PlanInterrupted):
        polish_field(get_robot("point_mass_2d"), scene.obstacles, extra, Deadline(cancel=cancelled))
    assert polish_field(get_robot("point_mass_2d"), scene.obstacles, extra, Deadline.after(60.0)).grid is not None
