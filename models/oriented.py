"""Oriented obstacles (ARCHITECTURE.md §6): unit quaternions in ROS order [x, y, z, w], the
cylinder type, and the batched signed distances of oriented boxes and cylinders, in torch
(guidance, polish, prefilter: `SolidTensors`, packed by `scenes.ObstacleTensors`) and in numpy
(OMPL's state checker, which runs in forked children where torch is not used).

Both shapes are measured in their own frame, `local = R^T (p - c)`. An oriented box is then the
axis-aligned box; a cylinder (axis along its local z, as ROS's SolidPrimitive CYLINDER) is a
2-D box in (radial distance, axial distance) with half sizes (radius, length / 2): its signed
distance is that of the 2-D box at (|local_xy|, |local_z|), exact inside and outside."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import coal
import numpy as np
import torch

__all__ = ["IDENTITY", "QUATERNION_TOLERANCE", "unit_quaternion", "quaternion_matrix", "orientation_errors",
           "is_identity", "coal_placement", "aabb_half_extents", "Cylinder", "SolidTensors", "SolidArrays"]

IDENTITY = (0.0, 0.0, 0.0, 1.0)     # [x, y, z, w]
QUATERNION_TOLERANCE = 1e-3         # |norm - 1| up to this is normalised; beyond it is refused


def unit_quaternion(values: Sequence[float], tolerance: float = QUATERNION_TOLERANCE) -> tuple[float, float, float, float]:
    """[x, y, z, w] normalised; ValueError (the reason) for a wrong length, a non-finite entry or
    a norm farther than `tolerance` from 1 (a typo, not rounding: refused rather than guessed)."""
    q = [float(v) for v in values]
    if len(q) != 4:
        raise ValueError(f"an orientation is a quaternion [x, y, z, w], got {len(q)} values")
    norm = math.sqrt(sum(v * v for v in q))
    if not math.isfinite(norm) or abs(norm - 1.0) > tolerance:
        raise ValueError(f"an orientation must be a unit quaternion [x, y, z, w] (norm within {tolerance} of 1), "
                         f"got norm {norm:.6g}")
    return tuple(v / norm for v in q)  # type: ignore[return-value]


def orientation_errors(orientation: Sequence[float] | None, dim: int) -> list[tuple[str, str]]:
    """The (field, reason) of an obstacle's `orientation` in a `dim`-D workspace."""
    if orientation is None:
        return []
    if dim != 3:
        return [("orientation", f"orientations are 3-D only; the workspace is {dim}-D")]
    try:
        unit_quaternion(orientation)
    except ValueError as exc:
        return [("orientation", str(exc))]
    return []


def quaternion_matrix(orientation: Sequence[float] | None) -> np.ndarray:
    """(3, 3) rotation of the unit quaternion [x, y, z, w] (normalised here; None: identity).
    Its columns are the shape's own axes in the world."""
    if orientation is None:
        return np.eye(3)
    x, y, z, w = np.asarray(orientation, dtype=np.float64) / np.linalg.norm(orientation)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def is_identity(orientation: Sequence[float] | None) -> bool:
    return orientation is None or all(float(v) == 0.0 for v in orientation[:3])


def coal_placement(center: Sequence[float], orientation: Sequence[float] | None = None) -> coal.Transform3s:
    """Coal's placement of a shape: rotation and centre (2-D centres sit at z = 0)."""
    c = np.zeros(3)
    c[:len(center)] = np.asarray(center, dtype=np.float64)
    return coal.Transform3s(quaternion_matrix(orientation), c)


def aabb_half_extents(rotation: np.ndarray, local_half: Sequence[float]) -> tuple[float, ...]:
    """Half extents of the world axis-aligned box holding the box of half sizes `local_half`
    rotated by `rotation`: sum_j |R_ij| h_j."""
    return tuple(float(v) for v in np.abs(rotation) @ np.asarray(local_half, dtype=np.float64))


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder along its own z axis (ROS's SolidPrimitive CYLINDER), `length` long and
    centred at `center`; `orientation` a unit quaternion [x, y, z, w] (None: along world z).
    3-D only."""

    center: tuple[float, ...]
    radius: float
    length: float
    orientation: tuple[float, float, float, float] | None = None

    def to_dict(self) -> dict:
        d = {"type": "cylinder", "center": list(self.center), "radius": self.radius, "length": self.length}
        if self.orientation is not None:
            d["orientation"] = list(self.orientation)
        return d

    def dimension_errors(self, dim: int) -> list[tuple[str, str]]:
        if dim != 3:
            return [("type", f"cylinders are 3-D only; the workspace is {dim}-D")]
        errors = [] if len(self.center) == 3 else [("center", f"needs 3 coordinates, got {len(self.center)}")]
        return errors + orientation_errors(self.orientation, dim)

    def rotation(self) -> np.ndarray:
        return quaternion_matrix(self.orientation)

    def coal_shape(self, dim: int):
        return coal.Cylinder(float(self.radius), float(self.length))

    def coal_placement(self, dim: int) -> coal.Transform3s:
        return coal_placement(self.center, self.orientation)

    # A cylinder is no rounded box. Its rounded-box form is the world axis-aligned box that holds
    # it, a conservative bound: the experts' cost never meets a cylinder (shipped and random scenes
    # hold spheres and axis-aligned boxes), and OMPL's state checker uses the bound only to skip
    # far obstacles and measures the exact distance near one (`exact_rounded_box` is False).
    exact_rounded_box = False

    def rounded_box(self) -> tuple[tuple[float, ...], tuple[float, ...], float]:
        r = float(self.radius)
        return tuple(self.center), aabb_half_extents(self.rotation(), (r, r, 0.5 * float(self.length))), 0.0


# --- batched signed distance, torch ---------------------------------------------------------

def _local(points: torch.Tensor, centers: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """(n, 3), (K, 3), (K, 3, 3) -> (n, K, 3): every point in every shape's frame, R^T (p - c)."""
    return torch.einsum("nkj,kji->nki", points[:, None, :] - centers, rotations)


def _box_sdf(q: torch.Tensor) -> torch.Tensor:
    """Signed distance of a box from q = |local| - half (..., m): |max(q, 0)| + min(max_i q_i, 0)."""
    outside_sq = q.clamp(min=0.0).square().sum(dim=-1)
    outside = torch.where(outside_sq > 0, outside_sq.clamp(min=1e-24).sqrt(), torch.zeros_like(outside_sq))
    return outside + q.amax(dim=-1).clamp(max=0.0)


def _box_gradient(q: torch.Tensor) -> torch.Tensor:
    """d sdf / d |local| of `_box_sdf` (n, m): towards the nearest surface point outside, along
    the nearest face's axis inside."""
    out = q.clamp(min=0.0)
    norm = out.norm(dim=-1, keepdim=True)
    face = torch.nn.functional.one_hot(q.argmax(dim=-1), q.shape[-1]).to(q.dtype)
    return torch.where(norm > 0, out / norm.clamp(min=1e-12), face)


def _sign(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x < 0, -torch.ones_like(x), torch.ones_like(x))  # 0 counts as +: a face is picked


def _cylinder_q(local: torch.Tensor, radius: torch.Tensor, half_length: torch.Tensor) -> torch.Tensor:
    rho_sq = local[..., 0].square() + local[..., 1].square()
    rho = torch.where(rho_sq > 0, rho_sq.clamp(min=1e-24).sqrt(), torch.zeros_like(rho_sq))
    return torch.stack([rho - radius, local[..., 2].abs() - half_length], dim=-1)


@dataclass(frozen=True)
class SolidTensors:
    """Oriented boxes (box_centers (B, 3), box_rotations (B, 3, 3), box_half_sizes (B, 3)) and
    cylinders (cyl_centers (C, 3), cyl_rotations (C, 3, 3), cyl_radii (C,), cyl_half_lengths (C,))
    for the batched signed distance; the rotations' columns are the shapes' axes in the world."""

    box_centers: torch.Tensor
    box_rotations: torch.Tensor
    box_half_sizes: torch.Tensor
    cyl_centers: torch.Tensor
    cyl_rotations: torch.Tensor
    cyl_radii: torch.Tensor
    cyl_half_lengths: torch.Tensor

    @staticmethod
    def pack(boxes: Sequence, cylinders: Sequence[Cylinder], device="cpu", dtype=torch.float32) -> "SolidTensors":
        """`boxes`: objects with `center`, `size`, `rotation()` (scenes.Box)."""
        kw = dict(device=device, dtype=dtype)
        rotations = lambda shapes: torch.tensor(np.array([s.rotation() for s in shapes]), **kw).reshape(-1, 3, 3)
        return SolidTensors(
            box_centers=torch.tensor([b.center for b in boxes], **kw).reshape(-1, 3),
            box_rotations=rotations(boxes),
            box_half_sizes=torch.tensor([b.size for b in boxes], **kw).reshape(-1, 3) * 0.5,
            cyl_centers=torch.tensor([c.center for c in cylinders], **kw).reshape(-1, 3),
            cyl_rotations=rotations(cylinders),
            cyl_radii=torch.tensor([c.radius for c in cylinders], **kw).reshape(-1),
            cyl_half_lengths=torch.tensor([c.length for c in cylinders], **kw).reshape(-1) * 0.5)

    @property
    def count(self) -> int:
        return self.box_centers.shape[0] + self.cyl_centers.shape[0]

    def distance(self, points: torch.Tensor) -> torch.Tensor:
        """(n, 3) -> (n,): the smallest signed distance to any of them (+inf if none)."""
        best = torch.full(points.shape[:1], float("inf"), dtype=points.dtype, device=points.device)
        if self.box_centers.numel():
            q = _local(points, self.box_centers, self.box_rotations).abs() - self.box_half_sizes
            best = torch.minimum(best, _box_sdf(q).amin(dim=-1))
        if self.cyl_centers.numel():
            q = _cylinder_q(_local(points, self.cyl_centers, self.cyl_rotations), self.cyl_radii, self.cyl_half_lengths)
            best = torch.minimum(best, _box_sdf(q).amin(dim=-1))
        return best

    def distance_with_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 3) -> distance (n,) and its analytic gradient (n, 3) (0 where there are none)."""
        best = torch.full(points.shape[:1], float("inf"), dtype=points.dtype, device=points.device)
        grad = torch.zeros_like(points)
        if self.box_centers.numel():
            q = _local(points, self.box_centers, self.box_rotations).abs() - self.box_half_sizes
            best, k = _box_sdf(q).min(dim=-1)
            rotation = self.box_rotations[k]                                   # (n, 3, 3)
            local = torch.einsum("nj,nji->ni", points - self.box_centers[k], rotation)
            g_local = _box_gradient(local.abs() - self.box_half_sizes[k]) * _sign(local)
            grad = torch.einsum("nij,nj->ni", rotation, g_local)
        if self.cyl_centers.numel():
            local = _local(points, self.cyl_centers, self.cyl_rotations)
            d_cyl, k = _box_sdf(_cylinder_q(local, self.cyl_radii, self.cyl_half_lengths)).min(dim=-1)
            rotation = self.cyl_rotations[k]
            local = torch.einsum("nj,nji->ni", points - self.cyl_centers[k], rotation)
            g2 = _box_gradient(_cylinder_q(local, self.cyl_radii[k], self.cyl_half_lengths[k]))
            rho = local[:, :2].norm(dim=-1, keepdim=True)
            radial = torch.where(rho > 0, local[:, :2] / rho.clamp(min=1e-30),
                                 torch.tensor([1.0, 0.0], dtype=points.dtype, device=points.device))
            g_local = torch.cat([g2[:, :1] * radial, g2[:, 1:] * _sign(local[:, 2:])], dim=-1)
            g_cyl = torch.einsum("nij,nj->ni", rotation, g_local)
            closer = d_cyl < best
            grad = torch.where(closer[:, None], g_cyl, grad)
            best = torch.where(closer, d_cyl, best)
        return best, grad


# --- the same distances in numpy ------------------------------------------------------------

def _box_sdf_np(q: np.ndarray) -> np.ndarray:
    return np.sqrt(np.square(np.maximum(q, 0.0)).sum(axis=-1)) + np.minimum(q.max(axis=-1), 0.0)


@dataclass(frozen=True)
class SolidArrays:
    """The shapes of `SolidTensors` in float64 numpy, one distance per shape."""

    centers: np.ndarray      # (K, 3)
    rotations: np.ndarray    # (K, 3, 3)
    half: np.ndarray         # (K, 3): a box's half sizes; a cylinder's (radius, 0, length / 2)
    cylinder: np.ndarray     # (K,) bool

    @staticmethod
    def pack(shapes: Sequence) -> "SolidArrays":
        """Oriented boxes (scenes.Box) and cylinders, in their order."""
        half = [(s.radius, 0.0, 0.5 * s.length) if isinstance(s, Cylinder) else tuple(0.5 * np.asarray(s.size))
                for s in shapes]
        return SolidArrays(np.array([s.center for s in shapes], dtype=np.float64).reshape(-1, 3),
                           np.array([s.rotation() for s in shapes], dtype=np.float64).reshape(-1, 3, 3),
                           np.array(half, dtype=np.float64).reshape(-1, 3),
                           np.array([isinstance(s, Cylinder) for s in shapes], dtype=bool))

    def distances(self, points: np.ndarray, which: np.ndarray | slice = slice(None)) -> np.ndarray:
        """(M, 3) -> (M, K') signed distances to the shapes `which` selects."""
        c, r, h, cyl = self.centers[which], self.rotations[which], self.half[which], self.cylinder[which]
        local = np.einsum("mkj,kji->mki", points[:, None, :] - c, r)
        box_q = np.abs(local) - h
        cyl_q = np.stack([np.hypot(local[..., 0], local[..., 1]) - h[:, 0], box_q[..., 2]], axis=-1)
        return np.where(cyl, _box_sdf_np(cyl_q), _box_sdf_np(box_q))
