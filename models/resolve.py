"""Validate a plan request once and resolve it: robot, scene and obstacles, start and goal,
limits, and every option the request leaves open taken from the model card's
recommendation. The planner trusts the ResolvedRequest and checks nothing again.

The wire schema (service.schemas) has already checked what needs no robot (types, ranges,
finite numbers); what needs the robot, the scene or the model is checked here, for HTTP and
in-process callers alike. Errors are typed: PlanInputError (field, reason) -> 422,
UnknownRobotError / UnknownSceneError -> 404.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np
import torch

from .budget import NO_DEADLINE, Deadline, WorkCost, work_cost
from .card import Recommendation
from .field.checkpoint import LoadedModel
from .oriented import unit_quaternion
from .requests import (FallbackMode, GoalPose, Guidance, GuidanceWeights, Limits, PlanRequest, RankingWeights, ReturnMode,
                       Solver)
from .robots import Robot, get_robot
from .sampler import guidance_start
from .scenes import Obstacle, load_scene
from .splines import fixed_rate_steps

# The shortest waypoint interval a request may ask for (s): a duration that leaves less per
# segment (5e-324 s made dt 0) is refused instead of dividing by zero in the limit check.
MIN_DT_S = 1e-9
# The longest motion the wire allows (s, service.schemas.MAX_DURATION_S): limits so small that
# the robot could not cross its position span in this time are refused (1e-300 made the
# minimum duration infinite).
MAX_MOTION_S = 1e5

class PlanInputError(ValueError):
    """A request that is well-formed but cannot be planned as asked (wrong dimension, ...)."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class DynamicLimits:
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray


@dataclass(frozen=True)
class ResolvedRequest:
    """A plan request checked against its robot, scene and model, every default filled in.

    start, goal: (dof,) float64, finite; goal is None for a pose goal (`goal_pose`, the Panda's
    hand: the planner solves its inverse kinematics). obstacles: the scene's, then the request's,
    each with `workspace_dim(robot)` coordinates. deadline: when the work stops (models.budget)."""

    model: LoadedModel
    robot: Robot
    start: np.ndarray
    goal: np.ndarray | None
    obstacles: tuple[Obstacle, ...]
    num_trajectories: int
    length: int
    solver: Solver
    steps: int
    polish_iterations: int
    guidance: GuidanceWeights
    limits: DynamicLimits
    duration: float | None
    seed: int
    return_mode: ReturnMode
    deadline: Deadline = NO_DEADLINE
    min_valid: int = 1
    fallback: FallbackMode = FallbackMode.AUTO
    ranking: RankingWeights = RankingWeights()
    scene_obstacles: int = 0  # the first this many of `obstacles` are the scene's (fixed per scene)
    goal_pose: GoalPose | None = None
    dt: float | None = None  # s: a fixed output rate instead of `length` points


def workspace_dim(robot: Robot) -> int:
    """Dimension of obstacle coordinates: configuration space for point robots, 3-D otherwise."""
    return robot.dof if robot.is_point else 3


def resolve_limits(robot: Robot, limits: Limits) -> DynamicLimits:
    def one(explicit, default, scale, name):
        if explicit is not None:
            if scale != 1.0:  # the contract's "scales, or explicit lists": a scale would be silently lost
                kind = name.removeprefix("max_")
                raise PlanInputError(f"limits.{kind}_scale", f"give either limits.{kind}_scale (or its MoveIt "
                                                             f"name) or limits.{name}, not both")
            values = np.asarray(explicit, dtype=float)
            if values.shape != (robot.dof,):
                raise PlanInputError(f"limits.{name}", f"needs {robot.dof} values for robot {robot.name}, "
                                                       f"got {values.size}")
            if not np.all(values > 0):
                raise PlanInputError(f"limits.{name}", "must be > 0")
            return values
        return default * scale

    resolved = DynamicLimits(one(limits.max_velocity, robot.max_velocity, limits.velocity_scale, "max_velocity"),
                             one(limits.max_acceleration, robot.max_acceleration, limits.acceleration_scale,
                                 "max_acceleration"),
                             one(limits.max_jerk, robot.max_jerk, limits.jerk_scale, "max_jerk"))
    # the slowest limits that still cross the position span within MAX_MOTION_S: rest to rest
    # at constant velocity, bang-bang acceleration, bang-bang jerk (span / T^k times 1, 4, 32)
    span = np.asarray(robot.upper - robot.lower, dtype=float)
    for k, (name, scale_name, factor) in enumerate((("max_velocity", "velocity_scale", 1.0),
                                                     ("max_acceleration", "acceleration_scale", 4.0),
                                                     ("max_jerk", "jerk_scale", 32.0)), start=1):
        values, floor = getattr(resolved, name.removeprefix("max_")), factor * span / MAX_MOTION_S**k
        slow = np.flatnonzero(~(values >= floor))
        if len(slow):
            i = int(slow[0])
            explicit = getattr(limits, name) is not None
            raise PlanInputError(f"limits.{name}[{i}]" if explicit else f"limits.{scale_name}",
                                 f"too small: {values[i]:.3g} on axis {i} of robot {robot.name}, at least "
                                 f"{floor[i]:.3g} is needed to cross its position span within {MAX_MOTION_S:g} s")
    return resolved


def guidance_weights(recommendation: Recommendation, guidance: Guidance, solver: Solver | None = None,
                     steps: int | None = None) -> GuidanceWeights:
    """The card's recommended weights with the request's overrides (None keeps the card's). The
    card's start fraction was chosen for its own solver and steps (models.calibration): at another
    setting guidance starts where `sampler.guidance_start` puts it (0.25, or 0 for one Euler step)."""
    weights = recommendation.guidance
    solver, steps = solver or recommendation.solver, steps or recommendation.steps
    if (solver, steps) != (recommendation.solver, recommendation.steps):
        weights = replace(weights, start_fraction=guidance_start(solver, steps))
    overrides = {k: v for k, v in (("collision", guidance.collision), ("smoothness", guidance.smoothness),
                                   ("prior", guidance.prior), ("start_fraction", guidance.start_fraction)) if v is not None}
    return replace(weights, **overrides)


def _configuration(values, name: str, robot: Robot) -> np.ndarray:
    if len(values) != robot.dof:
        raise PlanInputError(name, f"needs {robot.dof} values for robot {robot.name}, got {len(values)}")
    array = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(array)):
        raise PlanInputError(name, "values must be finite")
    return array


POSE_ROBOTS = ("panda",)
MIN_DT = 1e-4  # s: a 10 kHz output rate, above any controller's
# At a fixed rate dt, a batch is evaluated at this many points at most (trajectories x the
# longest one's points): what `length` allows, 256 x 1024 (ARCHITECTURE.md §7, `dt`)
MAX_FIXED_RATE_POINTS = 256 * 1024


def check_fixed_rate_size(trajectories: int, points: int, dt: float, longest: float) -> None:
    """PlanInputError on `dt` when a batch at that rate would pass MAX_FIXED_RATE_POINTS; the
    planner calls it again once the durations are known (models.finish.time_trajectories)."""
    if trajectories * points > MAX_FIXED_RATE_POINTS:
        coarsest = longest / (MAX_FIXED_RATE_POINTS // trajectories - 1)
        raise PlanInputError("dt", f"{dt:g} s is too fine for this answer: its longest trajectory lasts {longest:.4g} s, "
                                   f"{points} points x {trajectories} trajectories > {MAX_FIXED_RATE_POINTS}; use dt >= "
                                   f"{coarsest:.3g} s or fewer trajectories")  # robots whose hand a goal_pose places (models.panda_ik)


def _goal_pose(pose: GoalPose, robot: Robot) -> GoalPose:
    if robot.name not in POSE_ROBOTS:
        raise PlanInputError("goal_pose", f"pose goals are for the panda's hand (panda_hand), not robot {robot.name}; "
                                          "give goal, a configuration")
    position = np.asarray(pose.position, dtype=float)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise PlanInputError("goal_pose.position", f"needs 3 finite values, got {list(pose.position)}")
    try:
        orientation = unit_quaternion(pose.orientation)
    except ValueError as exc:
        raise PlanInputError("goal_pose.orientation", str(exc)) from None
    for name in ("position_tolerance", "orientation_tolerance"):
        value = getattr(pose, name)
        if not (np.isfinite(value) and value > 0):
            raise PlanInputError(f"goal_pose.tolerance.{name.split('_')[0]}",
                                 f"must be a finite number > 0, got {value}")
    return GoalPose(tuple(position.tolist()), orientation, float(pose.position_tolerance),
                    float(pose.orientation_tolerance))


def _goal(request: PlanRequest, robot: Robot) -> tuple[np.ndarray | None, GoalPose | None]:
    """Exactly one of a goal configuration and a pose goal."""
    if request.goal is not None and request.goal_pose is not None:
        raise PlanInputError("goal_pose", "give either goal (a configuration) or goal_pose, not both")
    if request.goal_pose is not None:
        return None, _goal_pose(request.goal_pose, robot)
    if request.goal is None:
        raise PlanInputError("goal", "a goal configuration is required (or goal_pose, for the panda's hand)")
    return _configuration(request.goal, "goal", robot), None


def _obstacles(request: PlanRequest, robot: Robot) -> tuple[tuple[Obstacle, ...], int]:
    """The scene's obstacles, then the request's; and how many are the scene's."""
    dim = workspace_dim(robot)
    scene = load_scene(request.scene) if request.scene is not None else None  # a name, never a path
    if scene is not None and scene.dim != dim:
        raise PlanInputError("scene", f"scene {scene.name!r} is {scene.dim}-D; robot {robot.name} needs a {dim}-D "
                                      "scene")
    for i, o in enumerate(request.obstacles):
        for name, reason in o.dimension_errors(dim):
            raise PlanInputError(f"obstacles[{i}].{name}", f"{reason} (robot {robot.name})")
    fixed = tuple(scene.obstacles) if scene else ()
    return fixed + tuple(request.obstacles), len(fixed)


def _check_ranges(request: PlanRequest) -> None:
    """The ranges of the wire schema, for in-process callers too (the wire answers them first)."""
    def at_least(name: str, value, low) -> None:
        if value is not None and not value >= low:
            raise PlanInputError(name, f"must be >= {low}, got {value}")

    at_least("num_trajectories", request.num_trajectories, 1)
    at_least("length", request.length, 8)
    at_least("steps", request.steps, 1)
    at_least("polish_iterations", request.polish_iterations, 0)
    at_least("min_valid", request.min_valid, 0)
    for name in ("duration", "length", "jerk"):
        value = getattr(request.ranking, name)
        if not (np.isfinite(value) and value >= 0):
            raise PlanInputError(f"ranking.{name}", f"must be a finite number >= 0, got {value}")
    for name in ("duration", "timeout_s"):
        value = getattr(request, name)
        if value is not None and not (np.isfinite(value) and value > 0):
            raise PlanInputError(name, f"must be a finite number > 0, got {value}")
    if request.dt is not None:
        if not (np.isfinite(request.dt) and request.dt >= MIN_DT):
            raise PlanInputError("dt", f"must be a finite number >= {MIN_DT} s, got {request.dt}")
        if request.duration is not None:  # the answer's size is known now: refused before planning
            steps = int(fixed_rate_steps(torch.tensor([float(request.duration)], dtype=torch.float64), request.dt))
            check_fixed_rate_size(request.num_trajectories, steps + 1, request.dt, steps * request.dt)
    elif request.duration is not None and not request.duration / (request.length - 1) >= MIN_DT_S:
        raise PlanInputError("duration", f"too short for {request.length} waypoints: {request.duration:.3g} s leaves "
                                         f"less than {MIN_DT_S:g} s between waypoints (at least "
                                         f"{MIN_DT_S * (request.length - 1):.3g} s)")


def resolve_request(request: PlanRequest, model: LoadedModel, deadline: Deadline | None = None) -> ResolvedRequest:
    """The one place a plan request is checked against its robot, scene and model (the wire schema
    has checked types and ranges before); options it leaves open come from the card. `deadline`
    (a caller's, e.g. the service's default and cancel flag) replaces the one `timeout_s` gives."""
    _check_ranges(request)
    robot = get_robot(request.robot)
    if model.robot != robot.name:
        raise PlanInputError("model", f"model {model.id!r} is for robot {model.robot!r}, not {robot.name!r}")
    start = _configuration(request.start, "start", robot)
    goal, goal_pose = _goal(request, robot)
    obstacles, scene_obstacles = _obstacles(request, robot)
    limits = resolve_limits(robot, request.limits)
    recommended = model.card.recommended
    seed = request.seed if request.seed is not None else int.from_bytes(os.urandom(4), "little")
    solver = request.solver if request.solver is not None else recommended.solver
    steps = request.steps if request.steps is not None else recommended.steps
    return ResolvedRequest(
        model=model, robot=robot, start=start, goal=goal, obstacles=obstacles,
        num_trajectories=request.num_trajectories, length=request.length, solver=solver, steps=steps,
        polish_iterations=(request.polish_iterations if request.polish_iterations is not None
                           else recommended.polish_iterations),
        guidance=guidance_weights(recommended, request.guidance, solver, steps),
        limits=limits, duration=request.duration, seed=seed, return_mode=request.return_mode,
        # resolved when the request arrives, so time spent queued counts against it too
        deadline=deadline if deadline is not None else Deadline.after(request.timeout_s),
        min_valid=request.min_valid, fallback=request.fallback, ranking=request.ranking,
        scene_obstacles=scene_obstacles, goal_pose=goal_pose, dt=request.dt)


def request_cost(request: ResolvedRequest) -> WorkCost:
    """What a resolved request asks of the planner (models.budget.WorkCost)."""
    return work_cost(request.num_trajectories, request.steps, request.solver, request.model.horizon,
                     request.polish_iterations, len(request.obstacles))
