"""The planner pipeline, no HTTP: ResolvedRequest -> check endpoints -> sample the field ->
finish (fit -> polish -> time -> verify -> rank, models.finish) -> fallback when too few are
valid (models.fallback) -> PlanResult. The request is validated once, before it gets here
(models.resolve): `plan_resolved` runs the pipeline on a ResolvedRequest, `plan(model,
request)` resolves and then plans (for in-process callers)."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from .collision import CollisionChecker
from .distance_grid import clearance_field
from .fallback import run_fallback
from .field.checkpoint import LoadedModel
from .finish import FinishInputs, Verified, finish, fit_for_horizon, select_returned
from .polish import PolishConfig
from .requests import FallbackMode, ModelInfo, PlanRequest, PlanResult, PlanStatus, StageTimings
from .resolve import ResolvedRequest, resolve_request
from .robots import Robot
from .sampler import sample_flow
from .scenes import ObstacleTensors


def endpoint_status(robot: Robot, checker: CollisionChecker, start: np.ndarray, goal: np.ndarray) -> PlanStatus | None:
    """Start/goal out of limits or in collision, answered before any sampling."""
    if not robot.within_limits(start):
        return PlanStatus.START_OUT_OF_LIMITS
    if not robot.within_limits(goal):
        return PlanStatus.GOAL_OUT_OF_LIMITS
    hits = checker.points_in_collision(np.stack([start, goal]))
    if hits[0]:
        return PlanStatus.START_IN_COLLISION
    if hits[1]:
        return PlanStatus.GOAL_IN_COLLISION
    return None


def _empty_result(status: PlanStatus, model: LoadedModel, started: float,
                  stages: StageTimings = StageTimings()) -> PlanResult:
    """No trajectories: an endpoint problem found before sampling, or the deadline passed."""
    total = (time.perf_counter() - started) * 1e3
    return PlanResult(status, None, (), 0, 0, model_info(model), replace(stages, total=total))


def model_info(model: LoadedModel) -> ModelInfo:
    return ModelInfo(model.id, model.robot, model.scene, model.sha256)


def finish_inputs(request: ResolvedRequest, checker: CollisionChecker) -> FinishInputs:
    """The finish's inputs for a request: the same for the field's samples and the fallback's."""
    split = request.scene_obstacles
    field = clearance_field(request.obstacles[:split], request.obstacles[split:], request.robot.dof,
                            tuple(request.robot.lower), tuple(request.robot.upper))
    return FinishInputs(request.robot, checker, fit_for_horizon(request.model.horizon), field, request.limits,
                        request.start, request.goal, request.length, PolishConfig(iterations=request.polish_iterations),
                        request.duration, ranking=request.ranking)


def plan_resolved(request: ResolvedRequest) -> PlanResult:
    """Run the pipeline on a resolved request (models.resolve); nothing is validated again."""
    started = time.perf_counter()
    model, robot, start, goal = request.model, request.robot, request.start, request.goal
    checker = CollisionChecker(robot, request.obstacles)
    status = endpoint_status(robot, checker, start, goal)
    if status is not None:
        return _empty_result(status, model, started)

    generator = torch.Generator().manual_seed(request.seed)
    t_sampling = time.perf_counter()
    channels = sample_flow(model, start, goal, request.num_trajectories,
                           ObstacleTensors.from_obstacles(request.obstacles, robot.dof, model.device),
                           robot.collision_radius, request.guidance, request.steps, request.solver, generator).channels
    sampled = StageTimings(sampling=(time.perf_counter() - t_sampling) * 1e3)
    if request.deadline is not None and time.perf_counter() > request.deadline:
        return _empty_result(PlanStatus.TIMED_OUT, model, started, sampled)
    inputs = finish_inputs(request, checker)
    verified, finished = finish(channels, inputs)
    stages = replace(finished, sampling=sampled.sampling)
    if request.deadline is not None and time.perf_counter() > request.deadline:
        return _empty_result(PlanStatus.TIMED_OUT, model, started, stages)
    num_valid = sum(t.valid for t in verified.trajectories)
    if request.fallback is FallbackMode.AUTO and num_valid < request.min_valid:
        # too few from the field: sampling-based paths through the same finish (models.fallback)
        outcome = run_fallback(request, inputs, needed=request.min_valid - num_valid)
        verified = Verified.merged((verified, *outcome.verified))
        num_valid = sum(t.valid for t in verified.trajectories)
        stages = replace(stages, fallback=outcome.timing.fallback)
        if request.deadline is not None and time.perf_counter() > request.deadline:
            return _empty_result(PlanStatus.TIMED_OUT, model, started, stages)
    returned, best = select_returned(verified, request.return_mode)
    timing = replace(stages, total=(time.perf_counter() - started) * 1e3)
    return PlanResult(PlanStatus.SUCCESS if num_valid else PlanStatus.NO_VALID_TRAJECTORY, best, returned,
                      len(verified.trajectories), num_valid, model_info(model), timing)


def plan(model: LoadedModel, request: PlanRequest) -> PlanResult:
    """For in-process callers: resolve the request against `model` (raising its typed input
    errors, models.resolve), then plan it."""
    return plan_resolved(resolve_request(request, model))
