"""The planner pipeline, no HTTP: PlanRequest -> check endpoints -> sample -> fit -> polish ->
time -> verify -> rank -> PlanResult. Each stage is a small function with typed hand-offs,
so the baselines can enter the same pipeline after their own sampling stage."""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from .field.checkpoint import LoadedModel
from .polish import PolishConfig, polish
from .requests import (Channels, Guidance, Limits, ModelInfo, PlanRequest, PlanResult, PlanStatus, ReturnMode, Solver,
                       TrajectoryResult)
from .robots import Robot, get_robot
from .sampler import GuidanceWeights, sample_flow
from .scenes import Obstacle, ObstacleTensors, load_scene
from .splines import QuinticFit, minimum_duration
from .verify import CollisionChecker, check_limits, positions_within_limits, verify_endpoints

# Relative slack on the minimum duration, so the certificate survives float64 rounding.
CERTIFICATE_TOLERANCE = 1e-9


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
class Timed:
    """A timed batch at the requested length: durations (N,), q/qd/qdd/jerk (N, L, d).

    certified (N,) bool: the continuous trajectory is proven within the velocity,
    acceleration and jerk limits at every instant (sound peak bounds,
    QuinticFit.derivative_bounds), so between any two of its waypoints the trajectory itself
    is a motion within the limits lasting exactly dt."""

    duration: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    jerk: torch.Tensor
    certified: torch.Tensor


def resolve_limits(robot: Robot, limits: Limits) -> DynamicLimits:
    def one(explicit, default, scale, name):
        if explicit is not None:
            values = np.asarray(explicit, dtype=float)
            if values.shape != (robot.dof,):
                raise PlanInputError(f"limits.{name}", f"needs {robot.dof} values, got {values.size}")
            if not np.all(values > 0):
                raise PlanInputError(f"limits.{name}", "must be > 0")
            return values
        return default * scale

    return DynamicLimits(one(limits.max_velocity, robot.max_velocity, limits.velocity_scale, "max_velocity"),
                         one(limits.max_acceleration, robot.max_acceleration, limits.acceleration_scale, "max_acceleration"),
                         one(limits.max_jerk, robot.max_jerk, limits.jerk_scale, "max_jerk"))


def request_obstacles(request: PlanRequest, dim: int) -> tuple[Obstacle, ...]:
    scene = load_scene(request.scene) if request.scene else None
    if scene is not None and scene.dim != dim:
        raise PlanInputError("scene", f"scene {scene.name!r} is {scene.dim}-D; robot {request.robot} needs {dim}-D")
    obstacles = tuple(scene.obstacles) if scene else ()
    for i, o in enumerate(request.obstacles):
        if len(o.center) != dim:
            raise PlanInputError(f"obstacles[{i}].center", f"needs {dim} coordinates for robot {request.robot}")
    return obstacles + tuple(request.obstacles)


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


def guidance_weights(card_defaults: dict, guidance: Guidance) -> GuidanceWeights:
    base = GuidanceWeights(**{k: v for k, v in card_defaults.items() if k in GuidanceWeights.__dataclass_fields__})
    overrides = {k: v for k, v in (("collision", guidance.collision), ("smoothness", guidance.smoothness),
                                   ("prior", guidance.prior), ("start_fraction", guidance.start_fraction)) if v is not None}
    return GuidanceWeights(**{**base.__dict__, **overrides})


def time_trajectories(fit: QuinticFit, control: torch.Tensor, length: int, limits: DynamicLimits,
                      duration: float | None) -> Timed:
    """Shortest duration within the limits (or the requested one), evaluated at `length`.

    Timed on sound peak bounds of the phase derivatives, not on a sampled grid: the
    minimum-duration trajectory is within the limits at every instant, and neither the timing
    nor its certificate costs more at a larger L."""
    peaks = fit.derivative_bounds(control, (1, 2, 3))                         # each (N, d)
    as_t = lambda v: torch.as_tensor(v, dtype=control.dtype)
    limit = (as_t(limits.velocity), as_t(limits.acceleration), as_t(limits.jerk))
    if duration is None:
        T = minimum_duration(*(p[:, None, :] for p in peaks), *limit) * (1.0 + CERTIFICATE_TOLERANCE)
    else:
        T = torch.full((control.shape[0],), float(duration), dtype=control.dtype)
    certified = torch.ones(control.shape[0], dtype=torch.bool)
    for k, (peak, lim) in enumerate(zip(peaks, limit), start=1):
        certified &= (peak / T[:, None] ** k <= lim).all(dim=1)
    s0, s1, s2, s3 = fit.evaluate(control, length, (0, 1, 2, 3))
    Tc = T[:, None, None]
    return Timed(T, s0, s1 / Tc, s2 / Tc**2, s3 / Tc**3, certified)


def trajectory_costs(timed: Timed) -> np.ndarray:
    """jerk integral (int |q'''|^2 dt, trapezoid) + path length, per trajectory."""
    T = timed.duration
    L = timed.q.shape[1]
    dt = (T / (L - 1))[:, None]
    sq = timed.jerk.pow(2).sum(dim=-1)
    jerk_integral = (0.5 * (sq[:, 1:] + sq[:, :-1]) * dt).sum(dim=1)
    length = (timed.q[:, 1:] - timed.q[:, :-1]).norm(dim=-1).sum(dim=1)
    return (jerk_integral + length).numpy().astype(float)


@dataclass(frozen=True)
class Verified:
    trajectories: tuple[TrajectoryResult, ...]  # in sample order
    order: np.ndarray  # ranking: valid by cost first, then invalid by cost


def verify_and_rank(robot: Robot, checker: CollisionChecker, timed: Timed, limits: DynamicLimits,
                    start: np.ndarray, goal: np.ndarray) -> Verified:
    q = timed.q.double().numpy()
    qd, qdd = timed.qd.double().numpy(), timed.qdd.double().numpy()
    T = timed.duration.double().numpy()
    dt = T / (q.shape[1] - 1)
    collision = checker.check(q)
    in_bounds = positions_within_limits(robot, q)
    ends_ok = verify_endpoints(q, start, goal)
    # Ruckig's per-segment check runs for the candidates only (the others are invalid anyway and
    # keep the waypoint-state verdict), and not for those the timing certified: their segments
    # have the trajectory itself as a witness (verify.check_limits, segments_for / certified)
    candidates = collision.collision_free & in_bounds & ends_ok
    certified = timed.certified.numpy()
    lim = check_limits(q, qd, qdd, dt, limits.velocity, limits.acceleration, limits.jerk,
                       segments_for=candidates, certified=certified)
    costs = trajectory_costs(timed)
    within = lim.within_limits & in_bounds
    valid = collision.collision_free & within & ends_ok
    # Ruckig still checks every segment of the best certified trajectory, so what the service
    # ranks first is Ruckig-verified whatever the certificate says (one trajectory: ~1 ms at L = 256)
    while True:
        best = int(np.lexsort((costs, ~valid))[0])
        if not (valid[best] and certified[best]):
            break
        audit = check_limits(q[best:best + 1], qd[best:best + 1], qdd[best:best + 1], dt[best:best + 1],
                             limits.velocity, limits.acceleration, limits.jerk)
        if audit.within_limits[0]:
            break
        # the certificate was wrong here: Ruckig's verdict stands, and the next one is audited
        valid[best] = within[best] = False
        lim.limit_ratio[best] = audit.limit_ratio[0]
    t_axes = [np.linspace(0.0, Ti, q.shape[1]) for Ti in T]
    trajectories = tuple(
        TrajectoryResult(float(T[i]), t_axes[i], q[i], qd[i], qdd[i], bool(collision.collision_free[i]),
                         float(collision.min_clearance[i]), bool(within[i]), float(lim.limit_ratio[i]),
                         float(costs[i]), bool(valid[i]))
        for i in range(q.shape[0]))
    order = np.lexsort((costs, ~valid))
    return Verified(trajectories, order)


def select_returned(verified: Verified, mode: ReturnMode) -> tuple[tuple[TrajectoryResult, ...], int | None]:
    ranked = [verified.trajectories[i] for i in verified.order]
    valid = [t for t in ranked if t.valid]
    if mode is ReturnMode.ALL:
        chosen = ranked
    elif mode is ReturnMode.BEST:
        chosen = valid[:1]
    else:
        chosen = valid
    return tuple(chosen), (0 if chosen and chosen[0].valid else None)


def finish(robot: Robot, checker: CollisionChecker, channels: Channels, fit: QuinticFit, obstacles_t,
           limits: DynamicLimits, start: np.ndarray, goal: np.ndarray, length: int, polish_config: PolishConfig,
           duration: float | None) -> tuple[Verified, dict[str, float]]:
    """fit -> polish -> time -> verify -> rank, shared by the learned planner and the baselines."""
    t0 = time.perf_counter()
    q = channels.q.double().clone()
    q[:, 0], q[:, -1] = torch.as_tensor(start), torch.as_tensor(goal)  # exact, not float32-rounded
    control = fit.fit(q, channels.qd.double(), channels.qdd.double())
    control[:, 0], control[:, -1] = q[:, 0], q[:, -1]  # S(0), S(1) are these control points exactly
    head, tail = control[:, :3], control[:, -3:]
    lower = torch.as_tensor(robot.lower, dtype=torch.float32)
    upper = torch.as_tensor(robot.upper, dtype=torch.float32)
    control = polish(control.float(), fit, obstacles_t, robot.collision_radius, lower, upper, polish_config).double()
    control[:, :3], control[:, -3:] = head, tail  # polish never moves these; keep their float64 values
    # A sample that left the workspace far behind (extreme guidance weights) or went non-finite
    # is pulled back to the straight line here: it is reported invalid-or-valid honestly by the
    # checks below instead of costing unbounded sub-steps or durations.
    control = sanitise(control, robot, start, goal)
    t1 = time.perf_counter()
    timed = time_trajectories(fit, control, length, limits, duration)
    verified = verify_and_rank(robot, checker, timed, limits, start, goal)
    t2 = time.perf_counter()
    return verified, {"polish": (t1 - t0) * 1e3, "verification": (t2 - t1) * 1e3}


def sanitise(control: torch.Tensor, robot: Robot, start: np.ndarray, goal: np.ndarray, slack: float = 1.0) -> torch.Tensor:
    """Replace control polygons that are non-finite or reach further than `slack` x the
    workspace extent outside the limits by the straight start-goal line (same endpoints)."""
    lower = torch.as_tensor(robot.lower, dtype=control.dtype)
    upper = torch.as_tensor(robot.upper, dtype=control.dtype)
    extent = upper - lower
    bad = ~torch.isfinite(control).all(dim=(1, 2)) | ((control < lower - slack * extent) |
                                                       (control > upper + slack * extent)).any(dim=(1, 2))
    if not bool(bad.any()):
        return control
    n = control.shape[1]
    s = torch.linspace(0.0, 1.0, n, dtype=control.dtype)[:, None]
    line = torch.as_tensor(start, dtype=control.dtype) + s * torch.as_tensor(goal - start, dtype=control.dtype)
    control = control.clone()
    control[bad] = line
    return control


def _empty_result(status: PlanStatus, model: LoadedModel, started: float) -> PlanResult:
    total = (time.perf_counter() - started) * 1e3
    return PlanResult(status, None, (), 0, 0, model_info(model), {"sampling": 0.0, "verification": 0.0, "total": total})


def model_info(model: LoadedModel) -> ModelInfo:
    return ModelInfo(model.id, model.robot, model.scene, model.sha256)


def validate_request(model: LoadedModel, request: PlanRequest) -> Robot:
    robot = get_robot(request.robot)
    if model.robot != robot.name:
        raise PlanInputError("model", f"model {model.id!r} is for robot {model.robot!r}, not {robot.name!r}")
    for name in ("start", "goal"):
        values = getattr(request, name)
        if len(values) != robot.dof:
            raise PlanInputError(name, f"needs {robot.dof} values for robot {robot.name}, got {len(values)}")
        if not np.all(np.isfinite(values)):
            raise PlanInputError(name, "values must be finite")
    return robot


@lru_cache(maxsize=8)
def fit_for_horizon(horizon: int) -> QuinticFit:
    """One fit operator per horizon, built once (QuinticFit is immutable)."""
    return QuinticFit.build(horizon)


def plan(model: LoadedModel, request: PlanRequest) -> PlanResult:
    started = time.perf_counter()
    robot = validate_request(model, request)
    start = np.asarray(request.start, dtype=float)
    goal = np.asarray(request.goal, dtype=float)
    limits = resolve_limits(robot, request.limits)
    obstacles = request_obstacles(request, robot.dof)
    checker = CollisionChecker(robot, obstacles)
    status = endpoint_status(robot, checker, start, goal)
    if status is not None:
        return _empty_result(status, model, started)

    rec = model.recommended
    solver = request.solver or Solver(rec.get("solver", "rk4"))
    steps = request.steps or int(rec.get("steps", 30))
    polish_iterations = request.polish_iterations if request.polish_iterations is not None else int(rec.get("polish_iterations", 30))
    weights = guidance_weights(rec.get("guidance", {}), request.guidance)
    seed = request.seed if request.seed is not None else int.from_bytes(os.urandom(4), "little")
    generator = torch.Generator().manual_seed(seed)
    deadline = started + request.timeout_s if request.timeout_s else None

    obstacles_t = ObstacleTensors.from_obstacles(obstacles, robot.dof)
    channels = sample_flow(model, start, goal, request.num_trajectories,
                           ObstacleTensors.from_obstacles(obstacles, robot.dof, model.device),
                           robot.collision_radius, weights, steps, solver, generator).channels
    t_sampled = time.perf_counter()
    if deadline is not None and t_sampled > deadline:
        return _empty_result(PlanStatus.TIMED_OUT, model, started)
    verified, stage_ms = finish(robot, checker, channels, fit_for_horizon(model.horizon), obstacles_t, limits, start, goal,
                                request.length, PolishConfig(iterations=polish_iterations), request.duration)
    if deadline is not None and time.perf_counter() > deadline:
        return _empty_result(PlanStatus.TIMED_OUT, model, started)
    returned, best = select_returned(verified, request.return_mode)
    num_valid = sum(t.valid for t in verified.trajectories)
    total = (time.perf_counter() - started) * 1e3
    timing = {"sampling": (t_sampled - started) * 1e3 + stage_ms["polish"], "verification": stage_ms["verification"],
              "total": total}
    return PlanResult(PlanStatus.SUCCESS if num_valid else PlanStatus.NO_VALID_TRAJECTORY, best, returned,
                      len(verified.trajectories), num_valid, model_info(model), timing)
