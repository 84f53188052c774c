"""Wire schemas of discovery (ARCHITECTURE.md §7): GET /robots (what each robot is: axes,
bounds, default limits, collision model, the models that plan for it) and GET /scenes (each
shipped scene: its obstacles and the models trained in it), built from the core's records."""
from __future__ import annotations

from dataclasses import asdict
from functools import lru_cache
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from flowmp.models.registry import RANDOM_SCENE, ModelRegistry
from flowmp.models.resolve import POSE_ROBOTS, workspace_dim
from flowmp.models.robots import get_robot, robot_names
from flowmp.models.scenes import load_scene, scene_names
from flowmp.models.worlds import collision_summary


class _Out(BaseModel):
    model_config = ConfigDict(frozen=True)


class BoundsOut(_Out):
    lower: list[float]
    upper: list[float]


class LimitsOut(_Out):
    """Per axis, what a request gets when its `limits` name none (scaled by its *_scale)."""

    velocity: list[float]
    acceleration: list[float]
    jerk: list[float]


class CollisionOut(_Out):
    """models.worlds.CollisionSummary: a point robot's sphere, or an arm's meshes and pairs."""

    kind: Literal["sphere", "meshes"]
    check_step: float = Field(description="m: the largest travel of any robot point between two exact checks")
    radius: float | None = Field(None, description="m, the sphere of a point robot")
    geometries: int | None = Field(None, description="collision geometries (link meshes, finger boxes)")
    self_collision_pairs: int | None = Field(None, description="pairs checked against each other (SRDF-filtered)")
    links: list[str] = Field([], description="links carrying collision geometry, base to fingers")
    guidance_spheres: int | None = Field(None, description="covering spheres for guidance and polish")
    source: str


class RobotOut(_Out):
    name: str
    dof: int
    joint_names: list[str] = Field(description="[dof] in the order of start, goal and every q column")
    units: dict[str, str] = Field(description="of positions, velocities, accelerations, jerks")
    position_bounds: BoundsOut
    default_limits: LimitsOut
    workspace_dimension: int = Field(description="coordinates of an obstacle's center")
    goal_pose: bool = Field(description="whether a request may give goal_pose (the hand's pose) instead of goal")
    collision: CollisionOut
    models: list[str] = Field(description="loaded checkpoints for this robot")
    default_model: str | None = Field(description="the checkpoint a request with no scene and no model gets")


class RobotsResponse(_Out):
    robots: list[RobotOut]


class SceneOut(_Out):
    name: str
    dimension: int
    workspace: BoundsOut
    obstacles: list[dict[str, Any]] = Field(description="as a request's obstacles (added when a request names it)")
    extra_obstacles: list[dict[str, Any]] = Field(
        description="the benchmark's objects the models never saw: not added by `scene`; send them as obstacles")
    robots: list[str] = Field(description="robots that plan in it (their workspace has its dimension)")
    models: list[str] = Field(description="loaded checkpoints trained in this scene (a request naming it gets the "
                                          "first); without one, the robot's scene-agnostic prior plans")


class ScenesResponse(_Out):
    scenes: list[SceneOut]


@lru_cache(maxsize=None)
def _robot_part(name: str) -> dict[str, Any]:
    """What does not depend on the loaded models (the Panda's collision model loads once)."""
    robot = get_robot(name)
    unit = "m" if robot.is_point else "rad"
    summary = asdict(collision_summary(robot))
    summary["links"] = list(summary["links"])
    return {"name": robot.name, "dof": robot.dof, "joint_names": list(robot.joint_names),
            "units": {"position": unit, "velocity": f"{unit}/s", "acceleration": f"{unit}/s^2", "jerk": f"{unit}/s^3"},
            "position_bounds": {"lower": robot.lower.tolist(), "upper": robot.upper.tolist()},
            "default_limits": {"velocity": robot.max_velocity.tolist(), "acceleration": robot.max_acceleration.tolist(),
                               "jerk": robot.max_jerk.tolist()},
            "workspace_dimension": workspace_dim(robot), "goal_pose": robot.name in POSE_ROBOTS,
            "collision": summary}


def robots_response(registry: ModelRegistry) -> RobotsResponse:
    robots = []
    for name in robot_names():
        models = sorted(m.id for m in registry.models.values() if m.robot == name)
        default = registry.select(name).id if models else None
        robots.append(RobotOut.model_validate({**_robot_part(name), "models": models, "default_model": default}))
    return RobotsResponse(robots=robots)


def scenes_response(registry: ModelRegistry) -> ScenesResponse:
    scenes = []
    for name in scene_names():
        scene = load_scene(name)
        robots = [r for r in robot_names() if workspace_dim(get_robot(r)) == scene.dim]  # as resolve accepts
        models = sorted(m.id for m in registry.models.values() if m.scene == name and m.scene != RANDOM_SCENE)
        scenes.append(SceneOut(name=scene.name, dimension=scene.dim,
                               workspace=BoundsOut(lower=list(scene.low), upper=list(scene.high)),
                               obstacles=[o.to_dict() for o in scene.obstacles],
                               extra_obstacles=[o.to_dict() for o in scene.extra_obstacles], robots=robots,
                               models=models))
    return ScenesResponse(scenes=scenes)
