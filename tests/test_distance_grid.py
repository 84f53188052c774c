"""The scene's distance grid read by the polish and the smoothing (models.distance_grid):
close to the exact signed distance, the request's own obstacles exact on top, and used only
where a 2-D scene has many obstacles."""
import torch

from flowmp.models.distance_grid import GRID_MIN_OBSTACLES, clearance_field
from flowmp.models.scenes import Box, ObstacleTensors, Sphere, load_scene, signed_distance_with_gradient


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


def test_request_obstacles_stay_exact_on_top():
    scene = load_scene("dense2d")
    scene_tensors = ObstacleTensors.from_obstacles(scene.obstacles, 2)
    candidates = torch.rand(2000, 2, generator=torch.Generator().manual_seed(1)) * 1.8 - 0.9
    free = candidates[signed_distance_with_gradient(candidates, scene_tensors)[0] > 0.15][:2]
    assert len(free) == 2
    (ax, ay), (bx, by) = free.tolist()
    extra = (Sphere((ax, ay), 0.04), Box((bx, by), (0.05, 0.05)))
    field = clearance_field(tuple(scene.obstacles), extra, 2, (-1.0, -1.0), (1.0, 1.0))
    points = torch.tensor([[ax, ay], [ax + 0.01, ay + 0.01], [bx, by]])  # inside the extras
    exact = signed_distance_with_gradient(points, ObstacleTensors.from_obstacles(tuple(scene.obstacles) + extra, 2))[0]
    assert torch.all(exact < 0) and torch.allclose(field.distance(points), exact, atol=1e-6)


def test_few_obstacles_or_3d_stay_analytic():
    few = tuple(Sphere((0.1 * i, 0.0), 0.05) for i in range(GRID_MIN_OBSTACLES - 1))
    assert clearance_field(few, (), 2, (-1.0, -1.0), (1.0, 1.0)).grid is None
    many_3d = tuple(Sphere((0.1 * i, 0.0, 0.0), 0.05) for i in range(2 * GRID_MIN_OBSTACLES))
    field = clearance_field(many_3d, (), 3, (-1.0,) * 3, (1.0,) * 3)
    assert field.grid is None and field.count == len(many_3d)
