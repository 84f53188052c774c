"""A 2-D scene's signed distance on a grid, for the polish and the smoothing (ARCHITECTURE.md §5,
steps 1 and 1b): each of their steps asks for the distance and its direction at 25 x 128
points, and in a scene of 30 obstacles the analytic form costs ~2 ms a step, most of a
dense scene's plan. The scene's obstacles are fixed, so their signed distance and its
gradient are tabulated once per scene on a regular grid and read bilinearly. A request's own
obstacles are written into a copy of that grid, each only over the nodes within GRID_BAND of
it (a few ms a request): analytic on top, they had been half of the polish's time in the
scenes with extra obstacles. Only these two heuristic stages read the grid: guidance, the
collision prefilter and the verdict (Coal) keep the exact distance."""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache

import torch

from .deadline import NO_DEADLINE, Deadline
from .scenes import Obstacle, ObstacleTensors, signed_distance, signed_distance_with_gradient

__all__ = ["DistanceGrid", "ClearanceField", "clearance_field", "prepare_scene_field"]

GRID_RESOLUTION = 512   # nodes per axis: ~4.9 mm cells over the padded 2.5 m
GRID_MIN_OBSTACLES = 8  # fewer: the analytic distance is as fast as the grid
GRID_PAD = 0.25         # the grid reaches this far beyond the workspace bounds
# m: a request's obstacles are written into the grid over the nodes this close to their bounding
# boxes, so the grid is exact (to the cells) wherever the distance is below it and at least it
# beyond. The polish and the smoothing read clearances below their levels only (the polish's
# 2 cm margin, the smoothing's keep 1 cm and room 5 cm, plus the robot's radius; a test holds
# the band above them).
GRID_BAND = 0.1
# nodes (in grids' worth) the band of a request's obstacles may cover before they stay analytic on
# top instead (a few workspace-sized boxes, or ~100 of 30 cm): hundreds would cost a second of writing
GRID_BAND_BUDGET = 4
BAND_CHECK_EVERY = 32   # obstacles written between deadline checks (512 small ones take ~0.2 s)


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
        lo, hi = _padded(lower, upper)
        axes = [torch.linspace(float(lo[k]), float(hi[k]), resolution) for k in range(2)]
        nodes = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 2)
        packed = torch.empty(len(nodes), 3)
        for s in range(0, len(nodes), chunk):
            sdf, grad = signed_distance_with_gradient(nodes[s:s + chunk], obstacles)
            packed[s:s + chunk, 0], packed[s:s + chunk, 1:] = sdf, grad
        return DistanceGrid(lo, (hi - lo) / (resolution - 1), resolution, packed)

    @staticmethod
    def far(lower: tuple[float, float], upper: tuple[float, float], resolution: int = GRID_RESOLUTION,
            level: float = GRID_BAND) -> "DistanceGrid":
        """A grid with no obstacle written in: distance `level` everywhere, no direction."""
        lo, hi = _padded(lower, upper)
        packed = torch.zeros(resolution * resolution, 3)
        packed[:, 0] = level
        return DistanceGrid(lo, (hi - lo) / (resolution - 1), resolution, packed)

    def with_obstacles(self, obstacles: tuple[Obstacle, ...], band: float = GRID_BAND,
                       deadline: Deadline = NO_DEADLINE) -> "DistanceGrid":
        """A copy with `obstacles` written in where they are nearer, over the nodes within `band`
        of each one's bounding box (exact there, in Coal's sense of the shapes: the analytic
        distance). One small batch per obstacle: a rectangle of nodes against one shape."""
        r = self.resolution
        packed = self.packed.clone()
        grid = packed.view(r, r, 3)
        for k, obstacle in enumerate(obstacles):
            if k % BAND_CHECK_EVERY == 0:
                deadline.check()
            center, half, radius = obstacle.rounded_box()
            window = _window(grid, self.lower, self.cell, center, half, float(radius) + band)
            if window is None:
                continue
            nodes, view = window
            sdf, grad = _rounded_box_distance(nodes, center, half, float(radius))
            nearer = sdf < view[..., 0]
            view[..., 0] = torch.where(nearer, sdf, view[..., 0])
            view[..., 1:] = torch.where(nearer[..., None], grad, view[..., 1:])
        return DistanceGrid(self.lower, self.cell, r, packed)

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


def _padded(lower: tuple[float, float], upper: tuple[float, float]) -> tuple[torch.Tensor, torch.Tensor]:
    """The corners of a grid over the workspace bounds, GRID_PAD beyond them."""
    return (torch.tensor(lower, dtype=torch.float32) - GRID_PAD, torch.tensor(upper, dtype=torch.float32) + GRID_PAD)


def _band_nodes(obstacles: tuple[Obstacle, ...], lower: torch.Tensor, cell: torch.Tensor, r: int,
                band: float = GRID_BAND) -> int:
    """How many nodes `DistanceGrid.with_obstacles` would write on a grid of this frame (counted
    with overlaps)."""
    total = 0
    for obstacle in obstacles:
        center, half, radius = obstacle.rounded_box()
        lo, hi = _node_range(r, lower, cell, center, half, float(radius) + band)
        total += max(0, hi[0] - lo[0] + 1) * max(0, hi[1] - lo[1] + 1)
    return total


def _node_range(r: int, lower: torch.Tensor, cell: torch.Tensor, center, half, reach: float):
    """First and last node index per axis within `reach` of the box center +- half, on a grid
    of r x r nodes; the range is empty (first > last) when it misses the grid."""
    lo = [int(math.floor((center[k] - half[k] - reach - float(lower[k])) / float(cell[k]))) for k in range(2)]
    hi = [int(math.ceil((center[k] + half[k] + reach - float(lower[k])) / float(cell[k]))) for k in range(2)]
    return [max(0, v) for v in lo], [min(r - 1, v) for v in hi]


def _window(grid: torch.Tensor, lower: torch.Tensor, cell: torch.Tensor, center, half, reach: float):
    """The nodes' coordinates (two axes: (a, 1) and (1, b)) and the view of `grid` (R, R, 3) over
    the nodes within `reach` of the box center +- half; None when none is on the grid."""
    lo, hi = _node_range(grid.shape[0], lower, cell, center, half, reach)
    if lo[0] > hi[0] or lo[1] > hi[1]:
        return None
    x = lower[0] + cell[0] * torch.arange(lo[0], hi[0] + 1, dtype=torch.float32)
    y = lower[1] + cell[1] * torch.arange(lo[1], hi[1] + 1, dtype=torch.float32)
    return (x[:, None], y[None, :]), grid[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1]


def _rounded_box_distance(nodes, center, half, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance (a, b) and unit direction (a, b, 2) from the rounded box (a sphere: no
    half extents; a box: no radius) at the nodes x (a, 1), y (1, b): the analytic form of
    models.scenes, broadcast over the window's two axes instead of over every node."""
    offset = [nodes[k] - center[k] for k in range(2)]
    q = [offset[k].abs() - half[k] for k in range(2)]
    out = [q[k].clamp(min=0.0) for k in range(2)]
    outside = (out[0].square() + out[1].square()).sqrt()                           # (a, b)
    inside = torch.maximum(q[0], q[1]).clamp(max=0.0)
    sdf = outside + inside - radius
    # outside: along the offset from the nearest surface point; inside: the nearest face's axis
    norm = outside.clamp(min=1e-12)
    along_x = (q[0] >= q[1]).to(torch.float32)
    gx = torch.where(outside > 0, offset[0].sign() * out[0] / norm, offset[0].sign() * along_x)
    gy = torch.where(outside > 0, offset[1].sign() * out[1] / norm, offset[1].sign() * (1.0 - along_x))
    return sdf, torch.stack(torch.broadcast_tensors(gx, gy), dim=-1)


@dataclass(frozen=True)
class ClearanceField:
    """The obstacles as the polish and the smoothing see them: through a grid (None: 3-D, or
    too few obstacles to be worth one), the rest analytic."""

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
                    lower: tuple[float, ...], upper: tuple[float, ...],
                    deadline: Deadline = NO_DEADLINE) -> ClearanceField:
    """In 2-D with at least GRID_MIN_OBSTACLES obstacles, a grid: a scene's many obstacles
    (built once per scene and kept) with the request's own written into a copy of it over
    their bands, or, for a scene of few, all of them banded into a new one; analytic on top
    instead where the bands would cover more than GRID_BAND_BUDGET grids' worth of nodes.
    Otherwise all analytic. `deadline` is checked while the bands are written."""
    scene_obstacles, request_obstacles = tuple(scene_obstacles), tuple(request_obstacles)
    everything = scene_obstacles + request_obstacles
    if dim != 2 or len(everything) < GRID_MIN_OBSTACLES:
        return ClearanceField(None, ObstacleTensors.from_obstacles(everything, dim))
    bounds = tuple(map(float, lower)), tuple(map(float, upper))
    none = ObstacleTensors.from_obstacles((), dim)
    scene = _scene_grid(scene_obstacles, *bounds) if len(scene_obstacles) >= GRID_MIN_OBSTACLES else None
    deadline.check()  # a scene's first grid (no warm-up built it) takes 0.3-1.7 s
    banded = request_obstacles if scene is not None else everything
    if not banded:
        return ClearanceField(scene, none)
    lo, hi = _padded(*bounds)   # the frame of the scene's grid and of a new one alike
    r = GRID_RESOLUTION
    if _band_nodes(banded, lo, (hi - lo) / (r - 1), r) > GRID_BAND_BUDGET * r * r:
        return ClearanceField(scene, ObstacleTensors.from_obstacles(banded, dim))
    base = scene if scene is not None else DistanceGrid.far(*bounds)
    return ClearanceField(base.with_obstacles(banded, deadline=deadline), none)
