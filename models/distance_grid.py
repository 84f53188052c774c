"""A scene's signed distance on a grid, for the polish and the smoothing (ARCHITECTURE.md §5,
steps 1 and 1b): each of their steps asks for the distance and its direction at 25 x 128
points, and in a scene of 30 obstacles the analytic form costs ~2 ms a step, most of a
dense scene's plan. The scene's obstacles are fixed, so their signed distance and its
gradient are tabulated once per scene on a regular grid and read bilinearly; a request's own
obstacles stay analytic on top. Only these two heuristic stages read the grid: guidance, the
collision prefilter and the verdict (Coal) keep the exact distance."""
from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache

import torch

from .scenes import Obstacle, ObstacleTensors, signed_distance, signed_distance_with_gradient

__all__ = ["DistanceGrid", "ClearanceField", "clearance_field", "prepare_scene_field"]

GRID_RESOLUTION = 512   # nodes per axis: ~4.9 mm cells over the padded 2.5 m
GRID_MIN_OBSTACLES = 8  # fewer: the analytic distance is as fast as the grid
GRID_PAD = 0.25         # the grid reaches this far beyond the workspace bounds


@dataclass(frozen=True)
class DistanceGrid:
    """Signed distance and its unit gradient at the nodes of a regular 2-D grid from `lower`
    with spacing `cell`, packed (R * R, 3) as [distance, gx, gy] (one gather per corner);
    bilinear between nodes, clamped outside."""

    lower: torch.Tensor
    cell: torch.Tensor
    resolution: int
    packed: torch.Tensor

    @staticmethod
    def build(obstacles: ObstacleTensors, lower: tuple[float, float], upper: tuple[float, float],
              resolution: int = GRID_RESOLUTION, chunk: int = 16384) -> "DistanceGrid":
        lo = torch.tensor(lower, dtype=torch.float32) - GRID_PAD
        hi = torch.tensor(upper, dtype=torch.float32) + GRID_PAD
        axes = [torch.linspace(float(lo[k]), float(hi[k]), resolution) for k in range(2)]
        nodes = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 2)
        packed = torch.empty(len(nodes), 3)
        for s in range(0, len(nodes), chunk):
            sdf, grad = signed_distance_with_gradient(nodes[s:s + chunk], obstacles)
            packed[s:s + chunk, 0], packed[s:s + chunk, 1:] = sdf, grad
        return DistanceGrid(lo, (hi - lo) / (resolution - 1), resolution, packed)

    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (...) and gradient (..., 2) at points (..., 2)."""
        shape, r = points.shape[:-1], self.resolution
        flat = points.reshape(-1, 2).to(self.packed.dtype)
        position = ((flat - self.lower) / self.cell).clamp(0.0, r - 1.0)
        base = position.floor().clamp(max=r - 2)
        w = position - base                                                     # (n, 2) in [0, 1]
        index = (base[:, 0] * r + base[:, 1]).long()
        row = lambda offset: self.packed.index_select(0, index + offset)        # (n, 3)
        wx, wy = w[:, :1], w[:, 1:]
        out = torch.lerp(torch.lerp(row(0), row(r), wx), torch.lerp(row(1), row(r + 1), wx), wy)
        return out[:, 0].reshape(shape).to(points.dtype), out[:, 1:].reshape(*shape, 2).to(points.dtype)


@dataclass(frozen=True)
class ClearanceField:
    """The obstacles as the polish and the smoothing see them: a scene's through its grid
    (None: none, or too few to be worth one), the rest analytic."""

    grid: DistanceGrid | None
    rest: ObstacleTensors

    @property
    def count(self) -> int:
        return self.rest.count + (1 if self.grid is not None else 0)

    def distance_with_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.grid is None:
            return signed_distance_with_gradient(points, self.rest)
        sdf, grad = self.grid.query(points)
        if self.rest.count:
            other, other_grad = signed_distance_with_gradient(points, self.rest)
            closer = other < sdf
            sdf, grad = torch.where(closer, other, sdf), torch.where(closer[..., None], other_grad, grad)
        return sdf, grad

    def distance(self, points: torch.Tensor) -> torch.Tensor:
        if self.grid is None:
            return signed_distance(points, self.rest)
        sdf = self.grid.query(points)[0]
        return torch.minimum(sdf, signed_distance(points, self.rest)) if self.rest.count else sdf


_BUILD_LOCK = threading.Lock()  # concurrent first requests of a scene build its grid once


@lru_cache(maxsize=16)
def _cached_grid(obstacles: tuple[Obstacle, ...], lower: tuple[float, float], upper: tuple[float, float]) -> DistanceGrid:
    return DistanceGrid.build(ObstacleTensors.from_obstacles(obstacles, 2), lower, upper)


def _scene_grid(obstacles: tuple[Obstacle, ...], lower: tuple[float, float], upper: tuple[float, float]) -> DistanceGrid:
    with _BUILD_LOCK:
        return _cached_grid(obstacles, lower, upper)


def prepare_scene_field(scene_obstacles: tuple[Obstacle, ...], dim: int, lower: tuple[float, ...],
                        upper: tuple[float, ...]) -> None:
    """Build (and keep) a scene's grid ahead of its first request: the service's warm-up calls
    this for each model's scene, so no request pays the ~0.3-1.7 s of a build."""
    clearance_field(scene_obstacles, (), dim, lower, upper)


def clearance_field(scene_obstacles: tuple[Obstacle, ...], request_obstacles: tuple[Obstacle, ...], dim: int,
                    lower: tuple[float, ...], upper: tuple[float, ...]) -> ClearanceField:
    """A grid for a 2-D scene's many obstacles (built once per scene and kept), the request's
    own obstacles analytic; otherwise all analytic."""
    if dim == 2 and len(scene_obstacles) >= GRID_MIN_OBSTACLES:
        return ClearanceField(_scene_grid(tuple(scene_obstacles), tuple(map(float, lower)), tuple(map(float, upper))),
                              ObstacleTensors.from_obstacles(request_obstacles, dim))
    return ClearanceField(None, ObstacleTensors.from_obstacles(tuple(scene_obstacles) + tuple(request_obstacles), dim))

