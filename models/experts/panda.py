"""The Panda's side of the expert generator (ARCHITECTURE.md §2): its contexts (one seeded
`sample_panda_scene` instance each), the covering-sphere clearance field that the CMA-ES cost
uses in place of a point's signed distance, and the exact check (Coal through
`PandaCollisionChecker`, sub-steps of `check_step`) that keeps or drops a trajectory.

Clearance of a configuration = the smallest of
- over the arm's covering spheres (links 1 to the fingers, `panda_kinematics`), distance of
  the centre to the nearest obstacle minus the radius (the rounded-box form of
  `models.scenes`: exact for spheres and axis-aligned boxes, all a Panda scene holds);
- over the same spheres, height of the lowest point above the floor plane z = 0 (the scenes
  keep start and goal there, `panda_scenes.above_floor`; the floor is no Coal object).
The spheres cover the links' collision geometry, so this is a lower bound on the arm's true
distance (up to the file's 1.5 mm surface tolerance): conservative, and negative where a
sphere overlaps an object the link itself clears. Self-collision is no cost term: Coal's
verdict (the exact check, and RRT-Connect's state validity) filters it; the spheres of
non-adjacent links overlap in about one free configuration in ten, so a sphere-pair hinge
would also push away valid postures.

The base (link 0) never moves: its distance is the same for every candidate and is left out.

The planner's `models.panda_world.PandaClearance` measures the same spheres for the polish and
the guidance (uncapped, with its joint gradient); this field is the gradient-free optimiser's:
capped, culled, with the floor. RRT-Connect's state validity is the planner's
(`models.worlds.state_checker`: joint limits and Coal); it does not know the floor, which the
CMA-ES run around each seed (its cost) and the exact check enforce.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..panda_collision import CHECK_STEP, PandaCollisionChecker, world_objects
from ..panda_kinematics import joint_poses, panda_kinematics
from ..panda_scenes import FAMILIES, PANDA_SCENE_NAMES, PandaSceneError, PandaSceneInstance, sample_panda_scene
from ..scenes import Obstacle

__all__ = ["PANDA_RANDOM", "PANDA_SCENES", "PandaSphereField", "PandaExactCheck", "PandaContext", "panda_context"]

PANDA_RANDOM = "panda-random"          # every family in turn: context i is FAMILIES[i % 4]
PANDA_SCENES = PANDA_SCENE_NAMES + (PANDA_RANDOM,)
REPORT_CAP = 1.0                       # m: the exact check's clearances are min(clearance, this)


def _rounded_box_distance(p: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """Signed distance of points p (..., 3) to rounded boxes obs (..., 7) = [centre, half size,
    radius], broadcast: |max(|p - c| - h, 0)| + min(max_i(|p - c| - h)_i, 0) - r."""
    q = (p - obs[..., :3]).abs_().sub_(obs[..., 3:6])
    inside = q.amax(dim=-1).clamp_(max=0.0)
    return q.clamp_(min=0.0).square_().sum(dim=-1).sqrt_().add_(inside).sub_(obs[..., 6])


class PandaSphereField:
    """Joint configurations (M, 7) -> clearance (M,) of the arm's covering spheres to the
    obstacles and the floor, capped at `cap` (exact below it), float32.

    The hot loop of the Panda's CMA-ES cost, so obstacles are culled per joint: the spheres on
    joint j lie within a ball (centre b_j, radius rho_j) fixed in joint j's frame, and the sdf
    is 1-Lipschitz, so an obstacle with sdf(b_j) - rho_j >= cap cannot bring any of them below
    the cap. Only the (configuration, obstacle) pairs that pass are measured sphere by sphere."""

    def __init__(self, obstacles: Sequence[Obstacle], cap: float = math.inf, floor: bool = True):
        kin = panda_kinematics()
        self.cap, self.floor = float(cap), bool(floor)
        rows = [list(c) + list(h) + [r] for c, h, r in (o.rounded_box() for o in obstacles)]
        if any(len(row) != 7 for row in rows):
            raise ValueError("the Panda's obstacles are 3-D")
        self.packed = torch.tensor(np.array(rows, dtype=np.float64).reshape(-1, 7), dtype=torch.float32)
        self.kin = kin
        self.groups = []
        for j in sorted(set(kin.sphere_joint.tolist()) - {0}):
            mask = kin.sphere_joint == j
            local, radii = kin.sphere_local[mask], kin.radii[mask]
            centre = 0.5 * (local.amin(dim=0) + local.amax(dim=0))
            reach = float(((local - centre).norm(dim=1) + radii).max())
            self.groups.append((j, local.T.contiguous().float(), radii.float(), centre.float(), reach))

    def parts(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """(M, 7) -> (obstacle clearance capped at `cap`, floor clearance uncapped), each (M,)."""
        q = torch.as_tensor(q).to(torch.float32).reshape(-1, 7)
        m = q.shape[0]
        rotation, translation = joint_poses(q, self.kin)
        world = torch.full((m,), self.cap)
        floor = torch.full((m,), math.inf)
        for j, local_t, radii, centre, reach in self.groups:
            r_j, t_j = rotation[:, j], translation[:, j]
            centres = (r_j.reshape(m * 3, 3) @ local_t).reshape(m, 3, -1).transpose(1, 2) + t_j[:, None]
            if self.floor:
                floor = torch.minimum(floor, (centres[..., 2] - radii).amin(dim=1))
            if not len(self.packed):
                continue
            ball = (r_j @ centre) + t_j                                                       # (M, 3)
            bound = _rounded_box_distance(ball[:, None, :], self.packed[None]) - reach        # (M, O)
            rows, obs = torch.nonzero(bound < self.cap, as_tuple=True)
            if len(rows):
                dist = (_rounded_box_distance(centres[rows], self.packed[obs][:, None, :]) - radii).amin(dim=1)
                world.scatter_reduce_(0, rows, dist, reduce="amin")
        return world.clamp_(max=self.cap), floor

    def __call__(self, q) -> torch.Tensor:
        world, floor = self.parts(q)
        return torch.minimum(world, floor).clamp_(max=self.cap)


@dataclass(frozen=True)
class ExactReport:
    collision_free: np.ndarray     # (N,) Coal free at every waypoint and sub-step, and above the floor
    min_clearance: np.ndarray      # (N,) smallest sphere clearance over the waypoints (<= REPORT_CAP)


class PandaExactCheck:
    """The exact verdict the expert solver asks of a checker, for the Panda: `check(q)` on
    (N, L, 7) joint trajectories, linear between waypoints. Collision free = Coal finds no
    contact (self or world) at the waypoints and the sub-steps that keep every point of the
    arm within `check_step` of the last check, and every covering sphere stays above the floor
    at the waypoints. min_clearance is the sphere model's (a lower bound, see the module notes)."""

    def __init__(self, obstacles: Sequence[Obstacle], check_step: float = CHECK_STEP):
        self.coal = PandaCollisionChecker(world_objects(obstacles), check_step=check_step)
        self.field = PandaSphereField(obstacles, cap=REPORT_CAP)

    def clearance(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(..., 7) -> sphere clearance and floor clearance (...,), float64."""
        q = np.asarray(q, dtype=np.float64)
        world, floor = self.field.parts(torch.as_tensor(q.reshape(-1, 7)))
        shape = q.shape[:-1]
        return (torch.minimum(world, floor).numpy().astype(np.float64).reshape(shape),
                floor.numpy().astype(np.float64).reshape(shape))

    def check(self, q) -> ExactReport:
        q = np.asarray(q, dtype=np.float64)
        clear, floor = self.clearance(q)
        free = self.coal.check(q).collision_free & (floor.min(axis=1) >= 0.0)
        return ExactReport(collision_free=free, min_clearance=clear.min(axis=1))


@dataclass(frozen=True)
class PandaContext:
    family: str
    scene_seed: int
    instance: PandaSceneInstance | None     # None: the family gave no valid instance for this seed


def panda_context(scene: str, index: int, scene_ss: np.random.SeedSequence) -> PandaContext:
    """Context `index` of a Panda dataset: family `scene` (or FAMILIES[index % 4] for
    'panda-random'), instance seed drawn from the context's own SeedSequence (uint32)."""
    if scene not in PANDA_SCENES:
        raise ValueError(f"unknown Panda scene {scene!r}; known: {', '.join(PANDA_SCENES)}")
    family = FAMILIES[index % len(FAMILIES)] if scene == PANDA_RANDOM else scene
    scene_seed = int(scene_ss.generate_state(1)[0])
    try:
        instance = sample_panda_scene(family, scene_seed)
    except PandaSceneError:
        instance = None
    return PandaContext(family, scene_seed, instance)
