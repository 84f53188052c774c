"""The planner pipeline, no HTTP: ResolvedRequest -> check endpoints (a pose goal: its inverse
kinematics) -> sample the field -> finish (fit -> polish -> time -> verify -> rank,
models.finish) -> fallback when too few are valid (models.fallback) -> PlanResult. The request
is validated once, before it gets here (models.resolve): `plan_resolved` runs the pipeline on a
ResolvedRequest, `plan(model, request)` resolves and then plans (for in-process callers).
What differs between robots (the checker, the clearance the polish and the guidance read) comes
from models.worlds."""
from __future__ import annotations

import time
from dataclasses import fields, replace

import numpy as np
import torch

from .budget import PlanInterrupted
from .fallback import FallbackSettings, run_fallback
from .field.checkpoint import LoadedModel
from .finish import FinishInputs, Verified, finish, fit_for_horizon, select_returned
from .polish import PolishConfig
from .smooth import SmoothConfig
from .requests import FallbackMode, ModelInfo, PlanRequest, PlanResult, PlanStatus, StageTimings
from .resolve import ResolvedRequest, resolve_request
from .robots import Robot
from .sampler import FlowSampler, sample_flow
from .worlds import collision_checker, guidance_field, polish_field

# A pose goal's batch is shared between the best this many IK solutions (ARCHITECTURE.md §7);
# the fallback searches towards up to FALLBACK_GOALS of them in turn (the nearest solution is not
# always reachable: measured on held-out cage queries, a path existed to the third and not the first)
IK_GOALS = 3
FALLBACK_GOALS = 8
# IK seeds: IK_SEEDS random ones, and IK_RETRY_SEEDS more when none of those gave a free solution
# (measured: 2 held-out cage and spheres3d goals with 64 seeds, all solved with 256 more), then up to
# IK_LAST_SEEDS more in chunks of IK_RETRY_SEEDS, the deadline checked between them, while it leaves
# IK_LAST_NEEDS_S: a goal behind a window (bench/panda_novel.py) whose few free solutions 320 seeds
# missed and 1024 found; 1024 seeds took 1.1 s on the 2-core CPU
IK_SEEDS, IK_RETRY_SEEDS, IK_LAST_SEEDS = 64, 256, 1024
IK_LAST_NEEDS_S = 3.0
# the first IK call drops a seed whose pose error has not fallen by a tenth in this many iterations
# (panda_ik); the retries, for goals that call left unsolved, run every seed to the end, as before:
# a blocked goal's converged-but-colliding seeds are what open the last retry
IK_STALL_WINDOW = 10
# a blocked IK solution starts a self-motion search of its own when its largest joint difference
# from every one searched from before is at least this (rad)
SELF_MOTION_SPREAD = 0.3


def endpoint_status(robot: Robot, checker, start: np.ndarray, goal: np.ndarray | None) -> PlanStatus | None:
    """Start/goal out of limits or in collision, answered before any sampling. goal None: the
    start alone (a pose goal's configurations come from IK, within the limits and free)."""
    if not robot.within_limits(start):
        return PlanStatus.START_OUT_OF_LIMITS
    if goal is not None and not robot.within_limits(goal):
        return PlanStatus.GOAL_OUT_OF_LIMITS
    hits = checker.points_in_collision(np.stack([start] if goal is None else [start, goal]))
    if hits[0]:
        return PlanStatus.START_IN_COLLISION
    if goal is not None and hits[1]:
        return PlanStatus.GOAL_IN_COLLISION
    return None


def _empty_result(status: PlanStatus, model: LoadedModel, started: float,
                  stages: StageTimings = StageTimings()) -> PlanResult:
    """No trajectories: an endpoint problem found before sampling, or the deadline passed."""
    total = (time.perf_counter() - started) * 1e3
    return PlanResult(status, None, (), 0, 0, model_info(model), replace(stages, total=total))


def model_info(model: LoadedModel) -> ModelInfo:
    return ModelInfo(model.id, model.robot, model.scene, model.sha256)


# The arm's polish and smoothing read its clearance at fewer points along a curve: each costs 75
# covering spheres through the kinematics (~40x a point's), and Coal's 1 cm sub-steps judge the
# whole motion afterwards; 48 of a 32-control-point quintic's points still see every span.
ARM_DENSE = 48
# The arm's polish steps in radians, not a point's metres: Adam's step (models.polish) is about the
# learning rate per control point per step, and 0.01 moved a joint too little to clear an object
# in 30 steps. Interleaved on 20 held-out queries each (cage, spheres, shelf + extra, table top +
# extra; field alone): 0.05-0.08 for 15 steps gave 0.05-0.23 more of the batch valid than 0.01
# for 30, at half the polish's time; a rate of 0.15 left fewer valid, with more jerk.
ARM_POLISH_LEARNING_RATE = 0.08


def finish_inputs(request: ResolvedRequest, checker, goal: np.ndarray | None = None) -> FinishInputs:
    """The finish's inputs for a request, for the field's samples and the fallback's alike.
    `goal`: instead of the request's, (d,) or one per trajectory (N, d): a pose goal's batch
    carries its IK solutions per row; the fallback's finish is given each goal in turn."""
    split = request.scene_obstacles
    field = polish_field(request.robot, request.obstacles[:split], request.obstacles[split:], request.deadline)
    dense = {} if request.robot.is_point else {"dense": ARM_DENSE}
    arm_polish = {} if request.robot.is_point else {**dense, "learning_rate": ARM_POLISH_LEARNING_RATE}
    return FinishInputs(request.robot, checker, fit_for_horizon(request.model.horizon), field, request.limits,
                        request.start, request.goal if goal is None else goal, request.length,
                        PolishConfig(iterations=request.polish_iterations, **arm_polish), request.duration,
                        ranking=request.ranking, smooth=SmoothConfig(**dense), dt=request.dt,
                        deadline=request.deadline)


def _pose_ik(request: ResolvedRequest, checker, random_seeds: int, rng, stall_window: int | None = None):
    """models.panda_ik.solve_ik for the request's pose goal: the start a given seed (and the
    ranking's reference), collision-free by the request's own checker; its IKResult (solutions
    best first)."""
    from . import panda_ik  # Pinocchio: only for a pose goal

    pose = request.goal_pose
    return panda_ik.solve_ik(pose.position, pose.orientation, seeds=request.start[None], rng=rng,
                             random_seeds=random_seeds, checker=checker.exact, position_tolerance=pose.position_tolerance,
                             orientation_tolerance=pose.orientation_tolerance, stall_window=stall_window)


def ik_goals(request: ResolvedRequest, checker) -> np.ndarray:
    """A pose goal's configurations (K, 7), best first (nearest the start), IK seeded from the
    request's seed; IK_RETRY_SEEDS more random seeds when the first IK_SEEDS found none, and
    IK_LAST_SEEDS more when those found none either, some reached the pose (it is blocked, not out
    of reach) and the deadline leaves the time. After each call that reached the pose only in
    collision, while the deadline has not passed, the arm's self-motion is searched
    (panda_ik.sweep_self_motion) from its blocked solutions, the nearest the start first, but for
    those within SELF_MOTION_SPREAD of an origin an earlier search walked from."""
    swept = np.zeros((0, request.robot.dof))

    def unblocked(result):
        nonlocal swept
        if result.found or _late(request):
            return result
        from .panda_ik import distinct

        fresh = result.blocked[np.argsort(np.linalg.norm(result.blocked - request.start, axis=1), kind="stable")]
        kept = distinct(np.concatenate([swept, fresh]), SELF_MOTION_SPREAD)  # the walked-from ones come first
        fresh = np.concatenate([swept, fresh])[kept[kept >= len(swept)]]
        if not len(fresh):
            return result
        freed = _self_motion(request, checker, fresh)
        swept = np.concatenate([swept, freed.blocked])  # the origins it walked from, the nearest first
        return freed if freed.found else result

    result = unblocked(_pose_ik(request, checker, IK_SEEDS, request.seed, IK_STALL_WINDOW))
    reached = result.converged
    if not result.found and not _late(request):
        result = unblocked(_pose_ik(request, checker, IK_RETRY_SEEDS, np.random.default_rng((request.seed, 1))))
        reached += result.converged
    remaining = request.deadline.remaining()
    if not result.found and reached and (remaining is None or remaining >= IK_LAST_NEEDS_S):
        for chunk in range(IK_LAST_SEEDS // IK_RETRY_SEEDS):
            if result.found or _late(request):
                break
            result = unblocked(_pose_ik(request, checker, IK_RETRY_SEEDS, np.random.default_rng((request.seed, 3, chunk))))
    return result.solutions


def _self_motion(request: ResolvedRequest, checker, blocked: np.ndarray):
    from . import panda_ik

    pose = request.goal_pose
    return panda_ik.sweep_self_motion(blocked, pose.position, pose.orientation, checker=checker.exact,
                                      position_tolerance=pose.position_tolerance,
                                      orientation_tolerance=pose.orientation_tolerance, spread=SELF_MOTION_SPREAD,
                                      reference=request.start)


def more_ik_goals(request: ResolvedRequest, checker, solutions: np.ndarray) -> np.ndarray:
    """`solutions` and, after them, the new ones IK_RETRY_SEEDS more random seeds find (the
    distinct ones, panda_ik.distinct): the fallback's searches get more goals to try. Only while
    the deadline leaves the fallback's finish reserve and a second of search beyond this IK
    (~0.15-0.3 s)."""
    from .panda_ik import distinct

    remaining = request.deadline.remaining()
    if remaining is not None and remaining < FallbackSettings.for_robot(request.robot).finish_reserve_s + 1.3:
        return solutions
    more = _pose_ik(request, checker, IK_RETRY_SEEDS, np.random.default_rng((request.seed, 2))).solutions
    candidates = np.concatenate([np.asarray(solutions).reshape(-1, request.robot.dof), more])
    return candidates[distinct(candidates)] if len(candidates) else candidates


def _shares(total: int, parts: int) -> list[int]:
    """`total` trajectories split as evenly as possible between at most `parts` goals (the first first)."""
    parts = min(parts, total)
    return [total // parts + (i < total % parts) for i in range(parts)]


def _added(a: StageTimings, b: StageTimings) -> StageTimings:
    return StageTimings(**{f.name: getattr(a, f.name) + getattr(b, f.name) for f in fields(StageTimings)})


def _late(request: ResolvedRequest) -> bool:
    return request.deadline.expired()


def plan_resolved(request: ResolvedRequest, sampler: FlowSampler = sample_flow) -> PlanResult:
    """Run the pipeline on a resolved request (models.resolve); nothing is validated again.
    The request's deadline (models.budget) stops the work between steps of every stage: past
    it, the answer holds the valid trajectories verified by then (TIMED_OUT, with what was
    spent, when there is none); cancelled, it is TIMED_OUT. A TIMED_OUT answer's timings are those
    of the stages completed before the interruption. `sampler` is sample_flow, or
    a service's batcher that merges concurrent requests' calls (the same samples)."""
    started = time.perf_counter()
    if _late(request):  # it waited in a queue past its deadline (or was cancelled there)
        return _empty_result(PlanStatus.TIMED_OUT, request.model, started)
    spent = [StageTimings()]  # what the stages cost so far: a TIMED_OUT answer reports it
    try:
        return _pipeline(request, started, sampler, spent)
    except PlanInterrupted:
        return _empty_result(PlanStatus.TIMED_OUT, request.model, started, spent[0])


def _pipeline(request: ResolvedRequest, started: float, sampler: FlowSampler,
              spent: list[StageTimings]) -> PlanResult:
    model, robot, start = request.model, request.robot, request.start
    checker = collision_checker(robot, request.obstacles)
    status = endpoint_status(robot, checker, start, request.goal)
    if status is not None:
        return _empty_result(status, model, started)
    stages = StageTimings()
    if request.goal_pose is None:
        goals = solutions = request.goal[None]
    else:
        t_ik = time.perf_counter()
        solutions = ik_goals(request, checker)
        goals = solutions[:IK_GOALS]
        stages = spent[0] = StageTimings(ik=(time.perf_counter() - t_ik) * 1e3)
        if not len(goals):
            return _empty_result(PlanStatus.NO_IK_SOLUTION, model, started, stages)
        if _late(request):
            return _empty_result(PlanStatus.TIMED_OUT, model, started, stages)

    generator = torch.Generator().manual_seed(request.seed)
    # the batch is shared between the goals (a pose goal's best IK solutions), each row ending at
    # its own: one sampler call and one finish for all of them (a call per share cost the network
    # evaluations and the finish's per-step overhead once per goal)
    shares = _shares(request.num_trajectories, len(goals))
    goal = goals[0] if len(shares) == 1 else np.repeat(goals[:len(shares)], shares, axis=0)
    t_sampling = time.perf_counter()
    guided = guidance_field(robot, request.obstacles, model.device, request.guidance.margin)
    channels = sampler(model, start, goal, request.num_trajectories, guided, robot.collision_radius,
                       request.guidance, request.steps, request.solver, generator, deadline=request.deadline).channels
    stages = spent[0] = replace(stages, sampling=(time.perf_counter() - t_sampling) * 1e3)
    t_field = time.perf_counter()
    inputs = finish_inputs(request, checker, goal)  # a point robot's grid takes the request's obstacles here
    field_ms = (time.perf_counter() - t_field) * 1e3
    request.deadline.check()
    verified, finished = finish(channels, inputs)
    # the clearance field serves the polish (and the smoothing): its build is the polish stage's
    stages = spent[0] = _added(stages, replace(finished, polish=finished.polish + field_ms, total=0.0))
    num_valid = sum(t.valid for t in verified.trajectories)
    if request.fallback is FallbackMode.AUTO and num_valid < request.min_valid and not _late(request):
        # too few from the field: sampling-based paths through the same finish (models.fallback),
        # towards any of the goals (a pose goal's IK solutions, more of them when it has few)
        if request.goal_pose is not None and len(solutions) < FALLBACK_GOALS:
            t_ik = time.perf_counter()
            solutions = more_ik_goals(request, checker, solutions)
            stages = spent[0] = replace(stages, ik=stages.ik + (time.perf_counter() - t_ik) * 1e3)
        t_fallback = time.perf_counter()
        first = replace(request, goal=goals[0])
        try:
            outcome = run_fallback(first, replace(inputs, goal=goals[0]), needed=request.min_valid - num_valid,
                                   goals=solutions[:FALLBACK_GOALS])
        except PlanInterrupted:  # cancelled: the answer is TIMED_OUT, with the fallback's time in it
            spent[0] = replace(stages, fallback=(time.perf_counter() - t_fallback) * 1e3)
            raise
        verified = Verified.merged((verified, *outcome.verified))
        num_valid = sum(t.valid for t in verified.trajectories)
        stages = replace(stages, fallback=(time.perf_counter() - t_fallback) * 1e3)
    if request.deadline.cancelled or (_late(request) and not num_valid):
        return _empty_result(PlanStatus.TIMED_OUT, model, started, stages)
    returned, best = select_returned(verified, request.return_mode)
    timing = replace(stages, total=(time.perf_counter() - started) * 1e3)
    return PlanResult(PlanStatus.SUCCESS if num_valid else PlanStatus.NO_VALID_TRAJECTORY, best, returned,
                      len(verified.trajectories), num_valid, model_info(model), timing)


def plan(model: LoadedModel, request: PlanRequest) -> PlanResult:
    """For in-process callers: resolve the request against `model` (raising its typed input
    errors, models.resolve), then plan it."""
    return plan_resolved(resolve_request(request, model))
