"""A robot's world for each stage of the planner (ARCHITECTURE.md §5, §6, §11): the one place
that asks which robot it is. Point robots keep their own (obstacles in configuration space:
`collision.CollisionChecker`, `distance_grid.clearance_field`, `scenes.ObstacleTensors`,
`baselines.ompl_rrt.StateChecker`); the Panda gets the same interfaces over joint
configurations (`models.panda_world`), built on first use so that Pinocchio loads only for it.

- `collision_checker`: `check(q)` -> CollisionReport, `points_in_collision(points)`;
- `polish_field`: `count`, `distance`, `distance_with_gradient` (the polish and the smoothing);
- `guidance_field`: the same interface on the model's device (the sampler's guidance);
- `state_checker`: OMPL's validity of one state (the fallback's RRT-Connect);
- `collision_summary`: what the exact check sees, in a few numbers (GET /robots).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from .collision import CollisionChecker
from .deadline import NO_DEADLINE, Deadline
from .distance_grid import clearance_field
from .robots import Robot
from .scenes import Obstacle, ObstacleTensors

__all__ = ["collision_checker", "polish_field", "guidance_field", "state_checker", "CollisionSummary",
           "collision_summary"]


def _arm(robot: Robot) -> None:
    if robot.name != "panda":
        raise NotImplementedError(f"no collision model for robot {robot.name!r}")


def collision_checker(robot: Robot, obstacles: Sequence[Obstacle]):
    """The exact checker of a request (Coal): CollisionChecker, or the Panda's PandaChecker."""
    if robot.is_point:
        return CollisionChecker(robot, obstacles)
    _arm(robot)
    from .panda_world import PandaChecker
    return PandaChecker(robot, obstacles)


def polish_field(robot: Robot, scene_obstacles: Sequence[Obstacle], request_obstacles: Sequence[Obstacle],
                 deadline: Deadline = NO_DEADLINE):
    """What the polish and the smoothing measure clearance with (CPU, float32); `deadline` is
    checked while a point robot's grid takes the request's obstacles."""
    if robot.is_point:
        return clearance_field(tuple(scene_obstacles), tuple(request_obstacles), robot.dof,
                               tuple(robot.lower), tuple(robot.upper), deadline)
    _arm(robot)
    from .panda_world import POLISH_CAP, PandaClearance
    return PandaClearance(tuple(scene_obstacles) + tuple(request_obstacles), cap=POLISH_CAP)


def guidance_field(robot: Robot, obstacles: Sequence[Obstacle], device: str | torch.device = "cpu",
                   margin: float = 0.0):
    """What the sampler's collision guidance measures, on the model's device. `margin`: the
    guidance's hinge (a card's): the arm's clearance is capped at twice it or POLISH_CAP, so
    the hinge's pull never reaches the cap."""
    if robot.is_point:
        return ObstacleTensors.from_obstacles(obstacles, robot.dof, device)
    _arm(robot)
    from .panda_world import POLISH_CAP, PandaClearance
    return PandaClearance(obstacles, device, cap=max(POLISH_CAP, 2.0 * margin))


def state_checker(robot: Robot, obstacles: Sequence[Obstacle], margin: float):
    """OMPL's state validity: within the limits and clear (point robots: by `margin` beyond the
    radius, analytic; the Panda: free by Coal's verdict of the world objects grown by `margin`)."""
    if robot.is_point:
        from .baselines.ompl_rrt import StateChecker
        return StateChecker(robot, obstacles, margin)
    _arm(robot)
    from .panda_world import PandaStateChecker
    return PandaStateChecker(robot, obstacles, margin)


@dataclass(frozen=True)
class CollisionSummary:
    """A robot's collision model in brief. kind: "sphere" (a point robot: one sphere of
    `radius`) or "meshes" (an arm: `geometries` link meshes and boxes on `links`, checked
    against each other in `self_collision_pairs` pairs, and `guidance_spheres` covering
    spheres for guidance and polish). check_step: the largest travel of any robot point
    between two exact checks (m). source: where the geometry comes from."""

    kind: str
    check_step: float
    radius: float | None = None
    geometries: int | None = None
    self_collision_pairs: int | None = None
    links: tuple[str, ...] = ()
    guidance_spheres: int | None = None
    source: str = ""


def collision_summary(robot: Robot) -> CollisionSummary:
    if robot.is_point:
        return CollisionSummary("sphere", robot.check_step, radius=robot.collision_radius,
                                source="a sphere at the configuration (obstacles live in configuration space)")
    _arm(robot)
    from .panda import panda_model
    from .panda_kinematics import panda_kinematics

    panda = panda_model()
    return CollisionSummary("meshes", robot.check_step, geometries=len(panda.collision_model.geometryObjects),
                            self_collision_pairs=len(panda.collision_model.collisionPairs), links=panda.link_names,
                            guidance_spheres=int(panda_kinematics().radii.numel()),
                            source="example-robot-data's Panda URDF (collision meshes, fingers open) and SRDF "
                                   "(disabled pairs), through Pinocchio")
