"""Scenes: obstacles (spheres, boxes, optionally oriented, and cylinders: `models.oriented`), the
shipped benchmark scenes, random obstacle fields, and a batched analytic signed distance in torch
(used for guidance, polish and as a prefilter; the collision verdict is Coal's, see `verify`)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib import resources
from importlib.resources.abc import Traversable
from typing import Iterable, Sequence

import coal
import numpy as np
import torch

from .oriented import Cylinder, SolidTensors, aabb_half_extents, coal_placement, is_identity, orientation_errors
from .oriented import quaternion_matrix, unit_quaternion


class UnknownSceneError(KeyError):
    """Raised for a scene name that is not shipped."""


class SceneFormatError(ValueError):
    """Raised for an obstacle or scene description that does not parse."""


# An obstacle type knows what only it can say: its JSON, its vector fields' dimensions, its
# Coal shape and placement, and its rounded-box form (centre, half size, radius: the experts'
# cost field; `exact_rounded_box` False where that form only holds the obstacle).
# The batched torch signed distance below packs each type for speed (ARCHITECTURE.md §11).

@dataclass(frozen=True)
class Sphere:
    center: tuple[float, ...]
    radius: float

    def to_dict(self) -> dict:
        return {"type": "sphere", "center": list(self.center), "radius": self.radius}

    def dimension_errors(self, dim: int) -> list[tuple[str, str]]:
        """(field, reason) for each vector field without `dim` entries."""
        return [] if len(self.center) == dim else [("center", f"needs {dim} coordinates, got {len(self.center)}")]

    def coal_shape(self, dim: int):
        return coal.Sphere(float(self.radius))

    def coal_placement(self, dim: int) -> coal.Transform3s:
        return coal_placement(self.center)

    exact_rounded_box = True

    def rounded_box(self) -> tuple[tuple[float, ...], tuple[float, ...], float]:
        return tuple(self.center), (0.0,) * len(self.center), float(self.radius)


@dataclass(frozen=True)
class Box:
    """A box; `size` holds the full edge lengths along its own axes, `orientation` (3-D only) is
    the unit quaternion [x, y, z, w] of those axes in the world (None: axis-aligned)."""

    center: tuple[float, ...]
    size: tuple[float, ...]
    orientation: tuple[float, float, float, float] | None = None

    def to_dict(self) -> dict:
        d = {"type": "box", "center": list(self.center), "size": list(self.size)}
        if self.orientation is not None:
            d["orientation"] = list(self.orientation)
        return d

    def dimension_errors(self, dim: int) -> list[tuple[str, str]]:
        errors = [] if len(self.center) == dim else [("center", f"needs {dim} coordinates, got {len(self.center)}")]
        if len(self.size) != dim:
            errors.append(("size", f"needs {dim} edge lengths, got {len(self.size)}"))
        return orientation_errors(self.orientation, dim) + errors

    @property
    def axis_aligned(self) -> bool:
        """No orientation, or the identity: the fast axis-aligned path of the signed distance."""
        return is_identity(self.orientation)

    def rotation(self) -> np.ndarray:
        return quaternion_matrix(self.orientation)

    def coal_shape(self, dim: int):
        """A 2-D box gets a z edge of max(1, largest edge), so that a point at z = 0 is never
        nearer the z faces than the x / y faces: the z = 0 slice of the 3-D box, and its
        signed distance, is exactly the 2-D box."""
        size = [float(s) for s in self.size]
        return coal.Box(*(size + [max(1.0, max(size))] if dim == 2 else size))

    def coal_placement(self, dim: int) -> coal.Transform3s:
        return coal_placement(self.center, None if self.axis_aligned else self.orientation)

    @property
    def exact_rounded_box(self) -> bool:
        return self.axis_aligned

    def rounded_box(self) -> tuple[tuple[float, ...], tuple[float, ...], float]:
        """Exact when axis-aligned. An oriented box's form is the world axis-aligned box holding
        it, a conservative bound rather than a cost term of its own: the experts' cost never
        meets one (shipped and random scenes are axis-aligned), and OMPL's state checker uses
        the bound only to skip far obstacles and measures the exact distance near one."""
        half = tuple(0.5 * s for s in self.size)
        return tuple(self.center), half if self.axis_aligned else aabb_half_extents(self.rotation(), half), 0.0


Obstacle = Sphere | Box | Cylinder


def obstacle_from_dict(d: dict, dim: int) -> Obstacle:
    kind = d.get("type")
    center = tuple(float(c) for c in d.get("center", ()))
    if len(center) != dim:
        raise SceneFormatError(f"obstacle center must have {dim} coordinates, got {len(center)}")
    if kind == "sphere":
        radius = float(d["radius"])
        if not radius > 0:
            raise SceneFormatError("sphere radius must be > 0")
        return Sphere(center, radius)
    orientation = _orientation(d.get("orientation"), dim)
    if kind == "box":
        size = tuple(float(s) for s in d["size"])
        if len(size) != dim or not all(s > 0 for s in size):
            raise SceneFormatError(f"box size must be {dim} positive edge lengths")
        return Box(center, size, orientation)
    if kind == "cylinder":
        radius, length = float(d["radius"]), float(d["length"])
        if dim != 3 or not (radius > 0 and length > 0):
            raise SceneFormatError("a cylinder is 3-D, with radius and length > 0")
        return Cylinder(center, radius, length, orientation)
    raise SceneFormatError(f"unknown obstacle type {kind!r} (expected 'sphere', 'box' or 'cylinder')")


def _orientation(values, dim: int) -> tuple[float, float, float, float] | None:
    if values is None:
        return None
    if dim != 3:
        raise SceneFormatError("orientations are 3-D only")
    try:
        return unit_quaternion(values)
    except ValueError as exc:
        raise SceneFormatError(str(exc)) from None


@dataclass(frozen=True)
class Scene:
    """A named set of obstacles in a `dim`-dimensional workspace.

    extra_obstacles are the benchmark's unseen objects; they are not part of `obstacles`
    unless `with_extra()` adds them.
    """

    name: str
    dim: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    obstacles: tuple[Obstacle, ...]
    extra_obstacles: tuple[Obstacle, ...] = field(default=())

    def with_obstacles(self, extra: Iterable[Obstacle], name: str | None = None) -> "Scene":
        return replace(self, name=name or self.name, obstacles=self.obstacles + tuple(extra))

    def with_extra(self) -> "Scene":
        return replace(self, name=f"{self.name}+extra", obstacles=self.obstacles + self.extra_obstacles,
                       extra_obstacles=())

    def tensors(self, device: str | torch.device = "cpu", dtype=torch.float32) -> "ObstacleTensors":
        return ObstacleTensors.from_obstacles(self.obstacles, self.dim, device, dtype)

    def to_dict(self) -> dict:
        return {"name": self.name, "dim": self.dim, "workspace": {"low": list(self.low), "high": list(self.high)},
                "obstacles": [o.to_dict() for o in self.obstacles],
                "extra_obstacles": [o.to_dict() for o in self.extra_obstacles]}


def scene_from_dict(d: dict) -> Scene:
    dim = int(d["dim"])
    ws = d.get("workspace", {"low": [-1.0] * dim, "high": [1.0] * dim})
    return Scene(
        name=str(d.get("name", "custom")),
        dim=dim,
        low=tuple(float(x) for x in ws["low"]),
        high=tuple(float(x) for x in ws["high"]),
        obstacles=tuple(obstacle_from_dict(o, dim) for o in d.get("obstacles", [])),
        extra_obstacles=tuple(obstacle_from_dict(o, dim) for o in d.get("extra_obstacles", [])),
    )


@lru_cache(maxsize=1)
def _shipped_scene_files() -> dict[str, Traversable]:
    """name -> file of every shipped scene, listed once (package data does not change)."""
    folder = resources.files("flowmp.models") / "data" / "scenes"
    return {p.name[:-5]: p for p in folder.iterdir() if p.name.endswith(".json")}


def scene_names() -> list[str]:
    return sorted(_shipped_scene_files())


def load_scene(name: str) -> Scene:
    """A shipped scene by name. The name is looked up among `scene_names()`, never joined into
    a path ("./dense2d", "../x" and "dense2d.json" are unknown names); each scene is read
    once and the immutable Scene shared."""
    if not isinstance(name, str) or name not in _shipped_scene_files():
        raise UnknownSceneError(f"unknown scene {name!r}; known: {', '.join(scene_names())}")
    return _read_scene(name)


@lru_cache(maxsize=None)
def _read_scene(name: str) -> Scene:
    return scene_from_dict(json.loads(_shipped_scene_files()[name].read_text()))


def empty_scene(dim: int) -> Scene:
    return Scene(name="empty", dim=dim, low=(-1.0,) * dim, high=(1.0,) * dim, obstacles=())


def random_scene(dim: int, rng: np.random.Generator, n_min: int = 4, n_max: int = 12) -> Scene:
    """A random obstacle field like the benchmark scenes: spheres and boxes in [-0.85, 0.85]^dim.

    Used for the scene-agnostic prior: each expert context gets a fresh field, so the model
    learns smooth, diverse detours rather than one scene's corridors.
    """
    count = int(rng.integers(n_min, n_max + 1))
    obstacles: list[Obstacle] = []
    for _ in range(count):
        center = tuple(float(c) for c in rng.uniform(-0.85, 0.85, size=dim))
        if rng.random() < 0.6:
            obstacles.append(Sphere(center, float(rng.uniform(0.08, 0.2))))
        else:
            obstacles.append(Box(center, tuple(float(s) for s in rng.uniform(0.1, 0.4, size=dim))))
    return Scene(name="random", dim=dim, low=(-1.0,) * dim, high=(1.0,) * dim, obstacles=tuple(obstacles))


@dataclass(frozen=True)
class ObstacleTensors:
    """Obstacles packed for batched signed distance.

    sphere_centers (S, d), sphere_radii (S,), box_centers (B, d), box_half_sizes (B, d) for the
    axis-aligned boxes; `solids` the oriented boxes and cylinders (3-D only, `models.oriented`).
    """

    sphere_centers: torch.Tensor
    sphere_radii: torch.Tensor
    box_centers: torch.Tensor
    box_half_sizes: torch.Tensor
    solids: SolidTensors | None = None

    @staticmethod
    def from_obstacles(obstacles: Sequence[Obstacle], dim: int, device="cpu", dtype=torch.float32) -> "ObstacleTensors":
        spheres = [o for o in obstacles if isinstance(o, Sphere)]
        boxes = [o for o in obstacles if isinstance(o, Box) and o.axis_aligned]
        oriented = [o for o in obstacles if isinstance(o, Box) and not o.axis_aligned]
        cylinders = [o for o in obstacles if isinstance(o, Cylinder)]
        if (oriented or cylinders) and dim != 3:
            raise ValueError(f"oriented boxes and cylinders are 3-D only, not {dim}-D")
        kw = dict(device=device, dtype=dtype)
        return ObstacleTensors(
            sphere_centers=torch.tensor([s.center for s in spheres], **kw).reshape(-1, dim),
            sphere_radii=torch.tensor([s.radius for s in spheres], **kw).reshape(-1),
            box_centers=torch.tensor([b.center for b in boxes], **kw).reshape(-1, dim),
            box_half_sizes=torch.tensor([b.size for b in boxes], **kw).reshape(-1, dim) * 0.5,
            solids=SolidTensors.pack(oriented, cylinders, device, dtype) if oriented or cylinders else None,
        )

    @property
    def count(self) -> int:
        return self.sphere_radii.shape[0] + self.box_centers.shape[0] + (self.solids.count if self.solids else 0)

    # the interface the polish and the smoothing read (models.distance_grid.ClearanceField too)
    def distance(self, points: torch.Tensor) -> torch.Tensor:
        return signed_distance(points, self)

    def distance_with_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return signed_distance_with_gradient(points, self)


def _needs_graph(points: torch.Tensor, obstacles: ObstacleTensors) -> bool:
    """Autograd records this call: the points or any obstacle tensor need a gradient."""
    if not torch.is_grad_enabled():
        return False
    tensors = [points, obstacles.sphere_centers, obstacles.sphere_radii, obstacles.box_centers,
               obstacles.box_half_sizes]
    if obstacles.solids is not None:
        tensors += [v for v in vars(obstacles.solids).values() if isinstance(v, torch.Tensor)]
    return any(t.requires_grad for t in tensors)


# The (points x obstacles) distance matrices of the two forms below (signed_distance and
# signed_distance_with_gradient), in place on their intermediates, each written once: they are the
# cost (memory traffic), ~1.8x less at the arm's 90,000 sphere centres x 16 objects. `axes`: the
# points' coordinates, contiguous, (..., 1) each.
def _sphere_distances(axes: list[torch.Tensor], obstacles: ObstacleTensors) -> torch.Tensor:
    centers = obstacles.sphere_centers
    sq = (axes[0] - centers[:, 0]).square_()
    for i in range(1, len(axes)):
        sq.add_((axes[i] - centers[:, i]).square_())
    return sq.clamp_(min=1e-24).sqrt_().sub_(obstacles.sphere_radii)                  # (..., S)


def _box_distances(axes: list[torch.Tensor], obstacles: ObstacleTensors) -> torch.Tensor:
    centers, half = obstacles.box_centers, obstacles.box_half_sizes
    q = [(a - centers[:, i]).abs_().sub_(half[:, i]) for i, a in enumerate(axes)]      # (..., B) each
    inside = q[0].clone()
    for qi in q[1:]:
        torch.maximum(inside, qi, out=inside)
    outside_sq = q[0].clamp_(min=0.0).square_()
    for qi in q[1:]:
        outside_sq.add_(qi.clamp_(min=0.0).square_())
    return outside_sq.sqrt_().add_(inside.clamp_(max=0.0))                             # (..., B)


def signed_distance(points: torch.Tensor, obstacles: ObstacleTensors) -> torch.Tensor:
    """Smallest signed distance from `points` (..., d) to any obstacle, shape (...).

    Negative inside an obstacle. +inf when there are no obstacles. Exact for spheres, boxes and
    cylinders (tests hold it to Coal). Computed one axis at a time on contiguous
    coordinates: broadcasting over a trailing axis of size d, or reading a transposed view,
    made this 3-5x slower, and it sits in every guidance and polish step.
    """
    if _needs_graph(points, obstacles):
        return _differentiable_signed_distance(points, obstacles)
    best = torch.full(points.shape[:-1], float("inf"), dtype=points.dtype, device=points.device)
    axes = [points[..., i].contiguous().unsqueeze(-1) for i in range(points.shape[-1])]  # (..., 1) each
    if obstacles.sphere_radii.numel():
        best = torch.minimum(best, _sphere_distances(axes, obstacles).amin(dim=-1))
    if obstacles.box_centers.numel():
        best = torch.minimum(best, _box_distances(axes, obstacles).amin(dim=-1))
    if obstacles.solids is not None:
        best = torch.minimum(best, obstacles.solids.distance(points.reshape(-1, points.shape[-1])).reshape(best.shape))
    return best


def _differentiable_signed_distance(points: torch.Tensor, obstacles: ObstacleTensors) -> torch.Tensor:
    """`signed_distance` out of place, for autograd (the tests' reference for the analytic
    gradients): a new obstacle type goes into both."""
    best = torch.full(points.shape[:-1], float("inf"), dtype=points.dtype, device=points.device)
    axes = [points[..., i].contiguous().unsqueeze(-1) for i in range(points.shape[-1])]  # (..., 1) each
    if obstacles.sphere_radii.numel():
        centers = obstacles.sphere_centers
        sq = sum((a - centers[:, i]).square() for i, a in enumerate(axes))  # (..., S)
        d_sph = sq.clamp(min=1e-24).sqrt() - obstacles.sphere_radii
        best = torch.minimum(best, d_sph.min(dim=-1).values)
    if obstacles.box_centers.numel():
        centers, half = obstacles.box_centers, obstacles.box_half_sizes
        q = [(a - centers[:, i]).abs() - half[:, i] for i, a in enumerate(axes)]  # (..., B) each
        outside_sq = sum(qi.clamp(min=0.0).square() for qi in q)
        inside = torch.stack(q).amax(dim=0).clamp(max=0.0)
        # sqrt of a clamped square keeps the gradient finite at the surface and inside
        outside = torch.where(outside_sq > 0, outside_sq.clamp(min=1e-24).sqrt(), torch.zeros_like(outside_sq))
        best = torch.minimum(best, (outside + inside).min(dim=-1).values)
    if obstacles.solids is not None:
        best = torch.minimum(best, obstacles.solids.distance(points.reshape(-1, points.shape[-1])).reshape(best.shape))
    return best


def signed_distance_with_gradient(points: torch.Tensor, obstacles: ObstacleTensors) -> tuple[torch.Tensor, torch.Tensor]:
    """`signed_distance(points)` (...,) and its gradient w.r.t. the points (..., d), analytic:
    the unit direction away from the nearest obstacle (for a box, from its nearest surface
    point outside, along the axis of the nearest face inside; oriented ones in their frame). The polish and the guidance
    call this in every step; autograd through `signed_distance` cost twice the forward.
    Gradient 0 where there are no obstacles."""
    if _needs_graph(points, obstacles):
        raise ValueError("signed_distance_with_gradient is analytic: differentiate signed_distance instead")
    shape, d = points.shape[:-1], points.shape[-1]
    flat = points.reshape(-1, d)
    n = flat.shape[0]
    best = torch.full((n,), float("inf"), dtype=points.dtype, device=points.device)
    grad = torch.zeros_like(flat)
    axes = [flat[:, i].contiguous().unsqueeze(-1) for i in range(d)]
    if obstacles.sphere_radii.numel():
        d_sph, k = _sphere_distances(axes, obstacles).min(dim=-1)
        diff = flat - obstacles.sphere_centers[k]
        grad = diff / diff.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        best = d_sph
    if obstacles.box_centers.numel():
        centers, half = obstacles.box_centers, obstacles.box_half_sizes
        d_box, k = _box_distances(axes, obstacles).min(dim=-1)
        rel = flat - centers[k]  # (n, d) relative to the nearest box
        qk = rel.abs() - half[k]
        out_part = qk.clamp(min=0.0)
        out_norm = out_part.norm(dim=-1, keepdim=True)
        face = torch.nn.functional.one_hot(qk.argmax(dim=-1), d).to(points.dtype)
        g_box = torch.where(out_norm > 0, out_part / out_norm.clamp(min=1e-12), face) * torch.sign(rel)
        closer = d_box < best
        grad = torch.where(closer[:, None], g_box, grad)
        best = torch.where(closer, d_box, best)
    if obstacles.solids is not None:
        d_solid, g_solid = obstacles.solids.distance_with_gradient(flat)
        closer = d_solid < best
        grad = torch.where(closer[:, None], g_solid, grad)
        best = torch.where(closer, d_solid, best)
    return best.reshape(shape), grad.reshape(*shape, d)
