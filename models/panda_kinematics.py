"""Differentiable, batched forward kinematics of the Panda in torch, and its collision spheres
(ARCHITECTURE.md §6).

Everything is read from the Pinocchio model of `models.panda` (joint placements, axes, the
link frames' placements), not copied: tests hold the link poses to Pinocchio's
`forwardKinematics` + `updateFramePlacements` and the spheres to the collision meshes.

The spheres (`models/data/panda_collision_spheres.yaml`, [x, y, z, radius] in each link's
frame) cover every vertex of every link's collision geometry, fingers and hand included.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
import pinocchio as pin
import torch

from .panda import PandaModel, joint_axis, panda_model

__all__ = ["PandaKinematics", "SphereGroup", "sphere_groups", "panda_kinematics", "kinematics_of", "joint_poses", "link_poses", "sphere_centers", "sphere_radii", "sphere_jacobian_at",
           "sphere_jacobian", "read_sphere_file"]

SPHERE_FILE = "panda_collision_spheres.yaml"


def read_sphere_file(text: str) -> dict[str, np.ndarray]:
    """{link: (n, 4) [x, y, z, radius]} from the sphere file's YAML subset: `link:` lines, each
    followed by `- [x, y, z, r]` rows; `#` starts a comment (a commented row is disabled)."""
    spheres: dict[str, list[list[float]]] = {}
    link = None
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.endswith(":"):
            link = line[:-1].strip()
            spheres.setdefault(link, [])
        elif line.startswith("- [") and line.endswith("]") and link is not None:
            row = [float(x) for x in line[3:-1].split(",")]
            if len(row) != 4 or not row[3] > 0:
                raise ValueError(f"line {number}: expected [x, y, z, radius > 0], got {raw!r}")
            spheres[link].append(row)
        else:
            raise ValueError(f"line {number}: cannot read {raw!r}")
    return {name: np.array(rows, dtype=np.float64).reshape(-1, 4) for name, rows in spheres.items() if rows}


@dataclass(frozen=True, eq=False)
class PandaKinematics:
    """The kinematic tree as float64 tensors (index 0 is the base, joints are 1..7).

    joint_parent:      (8,) parent joint of each joint (the base's is -1)
    joint_rotation / joint_translation: (8, 3, 3) / (8, 3) joint placement in the parent's frame
    joint_axis_skew:   (8, 3, 3) [a]x of each joint's unit axis in its own frame (0 for the base)
    link_names:        the K link frames (Pinocchio's BODY frames), in model order
    link_joint, link_rotation, link_translation: (K,), (K, 3, 3), (K, 3) frame placement on its joint
    sphere_link:       (S,) link name of each sphere
    sphere_joint, sphere_local: (S,), (S, 3) centre in its joint's frame
    radii:             (S,)
    """

    joint_parent: tuple[int, ...]
    joint_rotation: torch.Tensor
    joint_translation: torch.Tensor
    joint_axis_skew: torch.Tensor
    link_names: tuple[str, ...]
    link_joint: torch.Tensor
    link_rotation: torch.Tensor
    link_translation: torch.Tensor
    sphere_link: tuple[str, ...]
    sphere_joint: torch.Tensor
    sphere_local: torch.Tensor
    radii: torch.Tensor

    @property
    def dof(self) -> int:
        return len(self.joint_parent) - 1

    @staticmethod
    def build(panda: PandaModel, spheres: dict[str, np.ndarray]) -> "PandaKinematics":
        model = panda.model
        rotations, translations, skews, parents = [np.eye(3)], [np.zeros(3)], [np.zeros((3, 3))], [-1]
        for j in range(1, model.njoints):
            a = joint_axis(model, j)
            placement = model.jointPlacements[j]
            rotations.append(placement.rotation.copy())
            translations.append(placement.translation.copy())
            skews.append(np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]))
            parents.append(int(model.parents[j]))
        frames = [f for f in model.frames if f.type == pin.FrameType.BODY]
        index = {f.name: i for i, f in enumerate(model.frames)}
        s_link, s_joint, s_local, s_radius = [], [], [], []
        for link, rows in spheres.items():
            if link not in index:
                raise ValueError(f"sphere file names unknown link {link!r}")
            frame = model.frames[index[link]]
            for x, y, z, r in rows:
                s_link.append(link)
                s_joint.append(int(frame.parentJoint))
                s_local.append(frame.placement.rotation @ np.array([x, y, z]) + frame.placement.translation)
                s_radius.append(r)
        f64 = dict(dtype=torch.float64)
        return PandaKinematics(
            joint_parent=tuple(parents),
            joint_rotation=torch.tensor(np.array(rotations), **f64),
            joint_translation=torch.tensor(np.array(translations), **f64),
            joint_axis_skew=torch.tensor(np.array(skews), **f64),
            link_names=tuple(f.name for f in frames),
            link_joint=torch.tensor([int(f.parentJoint) for f in frames]),
            link_rotation=torch.tensor(np.array([f.placement.rotation for f in frames]), **f64),
            link_translation=torch.tensor(np.array([f.placement.translation for f in frames]), **f64),
            sphere_link=tuple(s_link),
            sphere_joint=torch.tensor(s_joint, dtype=torch.long),
            sphere_local=torch.tensor(np.array(s_local), **f64).reshape(-1, 3),
            radii=torch.tensor(s_radius, **f64))


@dataclass(frozen=True)
class SphereGroup:
    """The covering spheres one joint carries: their indices into the kinematics' order, centres
    in the joint's frame (S, 3), radii, and the ball (centre, reach) in that frame holding them."""

    joint: int
    index: torch.Tensor
    local: torch.Tensor
    radii: torch.Tensor
    centre: torch.Tensor
    reach: float


def sphere_groups(kin: PandaKinematics, dtype: torch.dtype) -> tuple[SphereGroup, ...]:
    """The covering spheres of each moving joint (the base's never move: Coal judges them at the
    waypoints), in `dtype`."""
    groups = []
    for j in sorted(set(kin.sphere_joint.tolist()) - {0}):
        index = torch.nonzero(kin.sphere_joint == j).flatten()
        local, radii = kin.sphere_local[index].to(dtype), kin.radii[index].to(dtype)
        centre = 0.5 * (local.amin(dim=0) + local.amax(dim=0))
        reach = float(((local - centre).norm(dim=1) + radii).max())
        groups.append(SphereGroup(j, index, local, radii, centre, reach))
    return tuple(groups)


@lru_cache(maxsize=1)
def panda_kinematics() -> PandaKinematics:
    return kinematics_of(panda_model())


def kinematics_of(panda: PandaModel) -> PandaKinematics:
    """The kinematics and covering spheres (the shipped sphere file) of an arm model."""
    text = (resources.files("flowmp.models") / "data" / SPHERE_FILE).read_text()
    with torch.inference_mode(False):  # cached by its callers: its tensors must take part in gradients
        return PandaKinematics.build(panda, read_sphere_file(text))


@lru_cache(maxsize=16)
def _rodrigues_terms(kin: PandaKinematics, dtype: torch.dtype, device: torch.device
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Joint j's rotation in its parent's frame is P_j (I + sin q [a]x + (1 - cos q) [a]x^2)
    (Rodrigues): P, P [a]x and P [a]x^2 (7, 3, 3) and the placements' translations (7, 3), in
    the dtype and device asked for, made once rather than at every call."""
    like = dict(dtype=dtype, device=device)
    # made outside inference mode (its tensors could not take part in a later autograd graph),
    # and copied, so no term shares storage with the kinematics' own tensors
    with torch.inference_mode(False), torch.no_grad():
        placement = kin.joint_rotation[1:].to(**like).clone()
        skew = kin.joint_axis_skew[1:].to(**like)
        return placement, placement @ skew, placement @ skew @ skew, kin.joint_translation[1:].to(**like).clone()


def _joint_poses(kin: PandaKinematics, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World poses of the base and every joint frame for q (B, 7): (B, 8, 3, 3), (B, 8, 3)."""
    if q.ndim != 2 or q.shape[-1] != kin.dof:
        raise ValueError(f"expected configurations of shape (B, {kin.dof}), got {tuple(q.shape)}")
    placement, turn_sin, turn_cos, offset = _rodrigues_terms(kin, q.dtype, q.device)
    batch = q.shape[0]
    # every joint's rotation in its parent's frame at once, then the chain's products
    local = (placement + torch.sin(q)[..., None, None] * turn_sin
             + (1 - torch.cos(q))[..., None, None] * turn_cos)                # (B, 7, 3, 3)
    rotations = [torch.eye(3, dtype=q.dtype, device=q.device).expand(batch, 3, 3)]
    translations = [q.new_zeros(batch, 3)]
    for j in range(1, kin.dof + 1):
        parent = kin.joint_parent[j]
        if parent == 0:   # the base's frame is the world's
            rotations.append(local[:, j - 1])
            translations.append(offset[j - 1].expand(batch, 3))
        else:
            r_parent = rotations[parent]
            rotations.append(r_parent @ local[:, j - 1])
            translations.append(translations[parent] + r_parent @ offset[j - 1])
    return torch.stack(rotations, dim=1), torch.stack(translations, dim=1)


def joint_poses(q: torch.Tensor, kin: PandaKinematics | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """World poses of the base (index 0) and every joint frame for q (B, 7): rotations
    (B, 8, 3, 3), translations (B, 8, 3), in q's dtype and device, differentiable in q. A
    sphere's centre is its joint's pose applied to `kin.sphere_local` (`sphere_joint` says which)."""
    return _joint_poses(kin or panda_kinematics(), q)


def link_poses(q: torch.Tensor, kin: PandaKinematics | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Every link frame's world pose for q (B, 7): rotations (B, K, 3, 3), translations (B, K, 3),
    in q's dtype and device (float32 or float64), differentiable in q."""
    kin = kin or panda_kinematics()
    r_joint, t_joint = _joint_poses(kin, q)
    like = dict(dtype=q.dtype, device=q.device)
    idx = kin.link_joint.to(q.device)
    r_of, t_of = r_joint[:, idx], t_joint[:, idx]                      # (B, K, 3, 3), (B, K, 3)
    rotations = r_of @ kin.link_rotation.to(**like)
    translations = t_of + (r_of @ kin.link_translation.to(**like).unsqueeze(-1)).squeeze(-1)
    return rotations, translations


def sphere_centers(q: torch.Tensor, kin: PandaKinematics | None = None) -> torch.Tensor:
    """World centres (B, S, 3) of the collision spheres for q (B, 7); radii: `sphere_radii`."""
    kin = kin or panda_kinematics()
    r_joint, t_joint = _joint_poses(kin, q)
    idx = kin.sphere_joint.to(q.device)
    local = kin.sphere_local.to(dtype=q.dtype, device=q.device)
    return t_joint[:, idx] + (r_joint[:, idx] @ local.unsqueeze(-1)).squeeze(-1)


def sphere_radii(dtype=torch.float32, device="cpu", kin: PandaKinematics | None = None) -> torch.Tensor:
    """(S,) radii of the collision spheres, in the order of `sphere_centers`."""
    kin = kin or panda_kinematics()
    return kin.radii.to(dtype=dtype, device=device)


def sphere_jacobian(q: torch.Tensor, sphere: torch.Tensor, kin: PandaKinematics | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """The centre (B, 3) of one chosen sphere per configuration (`sphere` (B,) indices into
    `sphere_centers`' order) and its Jacobian (B, 3, 7) for q (B, 7), analytic: turning
    revolute joint j moves a point c it carries at a_j x (c - o_j) per radian (a_j its world
    axis, o_j its origin), and joints after the sphere's own do not move it. No autograd graph:
    the polish and the guidance ask for it at every step."""
    kin = kin or panda_kinematics()
    return sphere_jacobian_at(*_joint_poses(kin, q), sphere, kin)


def sphere_jacobian_at(r_joint: torch.Tensor, t_joint: torch.Tensor, sphere: torch.Tensor,
                       kin: PandaKinematics) -> tuple[torch.Tensor, torch.Tensor]:
    """`sphere_jacobian` from joint poses already computed (`joint_poses`: (B, 8, 3, 3), (B, 8, 3))."""
    q = t_joint                                                        # dtype and device of the poses
    like = dict(dtype=q.dtype, device=q.device)
    sphere = sphere.to(q.device)
    joint = kin.sphere_joint.to(q.device)[sphere]                      # (B,)
    rows = torch.arange(q.shape[0], device=q.device)
    local = kin.sphere_local.to(**like)[sphere]
    center = t_joint[rows, joint] + (r_joint[rows, joint] @ local.unsqueeze(-1)).squeeze(-1)
    skew = kin.joint_axis_skew.to(**like)[1:]                          # (7, 3, 3): [a]x
    axis_local = torch.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], dim=-1)        # (7, 3)
    axis = (r_joint[:, 1:] @ axis_local.unsqueeze(-1)).squeeze(-1)     # (B, 7, 3) world axes
    moves = torch.cross(axis, center[:, None] - t_joint[:, 1:], dim=-1)  # (B, 7, 3)
    carried = torch.arange(1, kin.dof + 1, device=q.device)[None] <= joint[:, None]       # (B, 7)
    return center, (moves * carried[..., None].to(q.dtype)).transpose(1, 2)
