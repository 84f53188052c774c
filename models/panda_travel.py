"""How far any point of the Panda's collision geometry can move along a joint-space segment:
the bounds behind the sub-steps of the exact collision check (models.panda_collision, which
uses the sharper one only on segments the covering spheres prove clear of every object).

A segment is linear in joint space, q(s) = q_a + s dq for s in [0, 1]. Checks evenly spaced
n to a segment keep every point within `check_step` of the last check when n >= M / check_step,
M bounding every point's speed |dp/ds| over the segment. Two bounds, both sound; the smaller
one is used:

- **Joint reach** (`joint_reach`): a point moves at most sum_i |dq_i| r_i per unit s, r_i
  bounding its distance from joint i's axis in every configuration. Constant, so it holds
  everywhere, but r_i is the arm stretched out (1.1 m for the first two joints).
- **Speed at the ends** (`SegmentTravel`): the actual speed of every point at both ends of the
  segment, plus how much a speed can change along it. A point p on the chain moves at
  v_p = sum_i dq_i a_i x (p - o_i) (a_i, o_i: joint i's world axis and origin). Along the
  segment, a_i turns with the joints before it and p - o_i changes by at most the motion of
  p relative to joint i, so |dv_p/ds| <= K = sum_i |dq_i| (2 B_i R_i + sum_(j>=i) |dq_j| r_j),
  B_i = sum_(j<i) |dq_j|, R_i bounding |p - o_i| over the points joint i carries. A speed
  that changes by at most K per unit s is at most (|v(0)| + |v(1)| + K) / 2 in between.
  The speed, and the sum of a point's speeds at the two ends, are convex in p (v_p is affine in
  p for a rigid link), so over a convex geometry they peak at a vertex, and the bound is taken
  per sphere over the sum; each vertex lies within rho'_k of one of the covering spheres
  (models.panda_kinematics, radii grown here to hold every vertex of the convex geometry Coal
  checks), whose points move at most |v_c| + |w| rho'_k (w the link's angular velocity).

On the planner's trajectories (64 waypoints) the second bound is 30-60% of the first.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from .arrays import batched_paths
from .panda import PandaModel, geometry_vertices, joint_axis, panda_model
from .panda_kinematics import PandaKinematics, SphereGroup, joint_poses, panda_kinematics, sphere_groups

# the per-sphere speeds are summed in float32 (half the time of float64); their rounding, ~6e-8
# of |w| |c| (w x c - u cancels), is below 1e-5 of a speed that is at least |w| rho with rho of
# a centimetre or more, and this factor covers it ten times over
FLOAT32_MARGIN = 1.0 + 1e-4

__all__ = ["ChainReach", "chain_reach", "joint_reach", "SegmentTravel", "segment_travel"]


@dataclass(frozen=True)
class ChainReach:
    """Per joint i (7,), over every configuration and every point of the collision geometry
    that joint i moves (its link and every link after it):
    axis:   the largest distance from joint i's axis (r_i)
    origin: the largest distance from joint i's origin (R_i)"""

    axis: np.ndarray
    origin: np.ndarray


def _joint_points(panda: PandaModel) -> list[np.ndarray]:
    """The collision geometry's vertices in the frame of the joint that carries them, per joint
    (index 0 is the base): (V_j, 3) each."""
    model, geometry = panda.model, panda.solid_model
    points: list[list[np.ndarray]] = [[] for _ in range(model.njoints)]
    for obj in geometry.geometryObjects:
        v = geometry_vertices(obj.geometry)
        # GeometryObject.placement is the geometry's pose in its parent joint's frame
        points[obj.parentJoint].append(v @ obj.placement.rotation.T + obj.placement.translation)
    return [np.concatenate(p) if p else np.zeros((0, 3)) for p in points]


def chain_reach(panda: PandaModel) -> ChainReach:
    """r and R of every joint (`ChainReach`).

    Geometry on joint i sits fixed in joint i's frame, so its distances are exact. Geometry
    further out lies within R_(i+1) of joint i+1's origin (the triangle inequality along the
    chain: R_j = max(own vertices, |o_(j+1)| + R_(j+1)), each term constant in joint j's frame).
    Distances are convex, so over a mesh's hull or a box they peak at a vertex."""
    model = panda.model
    n = model.njoints - 1
    if any(model.parents[j] != j - 1 for j in range(1, n + 1)):
        raise NotImplementedError("chain_reach expects a serial chain")
    own = _joint_points(panda)
    radius = np.zeros(n + 2)                    # R_j; R_(n+1) = 0 stands for nothing beyond
    for j in range(n, 0, -1):
        beyond = np.linalg.norm(model.jointPlacements[j + 1].translation) + radius[j + 1] if j < n else 0.0
        radius[j] = max(np.linalg.norm(own[j], axis=1).max(initial=0.0), beyond)
    reach = np.zeros(n)
    for i in range(1, n + 1):
        a = joint_axis(model, i)

        def axis_distance(p):
            return np.linalg.norm(p - np.outer(p @ a, a), axis=-1)

        child = axis_distance(model.jointPlacements[i + 1].translation[None])[0] + radius[i + 1] if i < n else 0.0
        reach[i - 1] = max(axis_distance(own[i]).max(initial=0.0), child)
    axis, origin = reach, radius[1:n + 1].copy()
    axis.setflags(write=False)
    origin.setflags(write=False)
    return ChainReach(axis, origin)


def joint_reach(panda: PandaModel) -> np.ndarray:
    """r (7,): metres a point may move per radian of each joint (`ChainReach.axis`)."""
    return chain_reach(panda).axis


def _holding_radii(panda: PandaModel, kin: PandaKinematics) -> np.ndarray:
    """The covering spheres' radii, each grown so that every vertex of the convex collision
    geometry lies inside the sphere of its joint nearest to holding it (the sphere file's radii
    hold them to within a millimetre; this bound wants them inside)."""
    radii = kin.radii.numpy().copy()
    joint = kin.sphere_joint.numpy()
    local = kin.sphere_local.numpy()
    for j, points in enumerate(_joint_points(panda)):
        if not len(points):
            continue
        mine = np.flatnonzero(joint == j)
        if not len(mine):
            raise ValueError(f"joint {j} carries collision geometry but no covering sphere")
        gap = np.linalg.norm(points[:, None] - local[mine][None], axis=-1)      # (V, S_j)
        nearest = mine[np.argmin(gap - radii[mine][None], axis=1)]
        np.maximum.at(radii, nearest, gap[np.arange(len(points)), np.searchsorted(mine, nearest)])
    return radii


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b over the last axis, broadcasting (torch.linalg.cross took 4x as long here)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


@dataclass(frozen=True, eq=False)
class SegmentTravel:
    """The speed bound of the module docstring for one arm, built once (`segment_travel`)."""

    reach: ChainReach
    kinematics: PandaKinematics
    radii: np.ndarray          # (S,) covering radii grown to hold every vertex
    axis_local: torch.Tensor   # (7, 3) each joint's axis in its own frame
    groups: tuple[tuple[SphereGroup, torch.Tensor], ...]   # each moving joint's spheres, their grown radii (float32)

    @staticmethod
    def build(panda: PandaModel, kin: PandaKinematics) -> "SegmentTravel":
        axis_local = torch.tensor(np.array([joint_axis(panda.model, j) for j in range(1, panda.model.njoints)]))
        radii = _holding_radii(panda, kin)
        radii.setflags(write=False)
        grown = torch.tensor(radii, dtype=torch.float32)
        groups = tuple((g, grown[g.index]) for g in sphere_groups(kin, torch.float64))
        return SegmentTravel(chain_reach(panda), kin, radii, axis_local, groups)

    def joint_reach_bound(self, q) -> np.ndarray:
        """(N, L - 1): sum_i |dq_i| r_i per segment of (N, L, 7) paths."""
        return np.abs(np.diff(batched_paths(q), axis=1)) @ self.reach.axis

    def bound(self, q) -> np.ndarray:
        """(N, L - 1): the largest speed |dp/ds| any point of the arm can reach on each segment of
        (N, L, 7) joint paths, the smaller of the two bounds; metres per segment. NaN where a
        waypoint is not finite."""
        q = batched_paths(q)
        n, length, dof = q.shape
        if length < 2:
            return np.zeros((n, 0))
        kin = self.kinematics
        with torch.no_grad():
            rotation, origin = joint_poses(torch.from_numpy(np.ascontiguousarray(q.reshape(-1, dof))), kin)
            axes = (rotation[:, 1:] @ self.axis_local.unsqueeze(-1)).squeeze(-1).reshape(n, length, dof, 3)
            origins = origin[:, 1:].reshape(n, length, dof, 3)
            dq = torch.from_numpy(np.diff(q, axis=1))                             # (N, L - 1, 7)
            # the spheres of each moving joint J: centres (N, L, S_J, 3)
            groups = []
            for g, radii in self.groups:
                centers = origin[:, g.joint, None] + g.local @ rotation[:, g.joint].transpose(1, 2)
                groups.append((g.joint, centers.reshape(n, length, -1, 3).to(torch.float32), radii))
            speeds = [0] * len(groups)
            for at in (slice(0, -1), slice(1, None)):
                # joints 1..J turn a sphere on joint J at w = sum_(j<=J) dq_j a_j and move its centre at
                # sum_(j<=J) dq_j a_j x (c - o_j) = w x c - sum_(j<=J) dq_j a_j x o_j
                turn = dq[..., None] * axes[:, at]
                spin = torch.cumsum(turn, dim=2).to(torch.float32)                # (N, L - 1, 7, 3)
                shift = torch.cumsum(_cross(turn, origins[:, at]), dim=2).to(torch.float32)
                for k, (j, centers, radii) in enumerate(groups):
                    w, u, c = spin[:, :, j - 1, None], shift[:, :, j - 1, None], centers[:, at]
                    v = _cross(w, c) - u
                    speeds[k] = speeds[k] + v.square().sum(dim=-1).sqrt() + w.square().sum(dim=-1).sqrt() * radii
            ends = torch.stack([s.amax(dim=-1) for s in speeds], dim=-1).amax(dim=-1)    # (N, L - 1)
            step = dq.abs()
            reach_axis, reach_origin = torch.tensor(self.reach.axis), torch.tensor(self.reach.origin)
            before = torch.cumsum(step, dim=-1) - step                            # B_i
            after = torch.flip(torch.cumsum(torch.flip(step * reach_axis, [-1]), dim=-1), [-1])   # sum_(j>=i) |dq_j| r_j
            change = (step * (2 * before * reach_origin + after)).sum(dim=-1)     # K
            speed = ((ends.double() * FLOAT32_MARGIN + change) / 2).numpy()
        return np.minimum(self.joint_reach_bound(q), speed)


@lru_cache(maxsize=1)
def segment_travel() -> SegmentTravel:
    return SegmentTravel.build(panda_model(), panda_kinematics())
