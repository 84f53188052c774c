"""The finish, shared by the field, the fallback and the baselines (ARCHITECTURE.md §5):
sampled channels -> fit -> polish -> time -> verify -> rank. Everything here is batched over
the trajectories; the verdict is Coal's (collision) and Ruckig's (limits)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from .budget import NO_DEADLINE, Deadline
from .collision import CollisionChecker
from .distance_grid import ClearanceField
from .limits import LimitReport, check_limits
from .polish import PolishConfig, polish
from .metrics import normalised_jerk, path_length
from .requests import Channels, RankingWeights, ReturnMode, Source, StageTimings, TrajectoryResult
from .resolve import DynamicLimits
from .retime import RetimeConfig, retime_controls
from .smooth import ClearanceGuard, SmoothConfig, smooth_controls
from .robots import Robot
from .scenes import ObstacleTensors
from .splines import QuinticFit, minimum_duration
from .verify import positions_within_limits, trajectory_reports, verify_endpoints

# Relative slack on the minimum duration, so the certificate survives float64 rounding.
CERTIFICATE_TOLERANCE = 1e-9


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


def _limit_tensors(limits: DynamicLimits, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return tuple(torch.as_tensor(v, dtype=dtype) for v in (limits.velocity, limits.acceleration, limits.jerk))


def certified_duration(fit: QuinticFit, control: torch.Tensor, limits: DynamicLimits) -> torch.Tensor:
    """The shortest uniform-timing duration (N,) that the peak bounds prove within the limits."""
    peaks = fit.derivative_bounds(control, (1, 2, 3))
    limit = _limit_tensors(limits, control.dtype)
    return minimum_duration(*(p[:, None, :] for p in peaks), *limit) * (1.0 + CERTIFICATE_TOLERANCE)


def time_trajectories(fit: QuinticFit, control: torch.Tensor, length: int, limits: DynamicLimits,
                      duration: float | None) -> Timed:
    """Shortest duration within the limits (or the requested one), evaluated at `length`.

    Timed on sound peak bounds of the phase derivatives, not on a sampled grid: the
    minimum-duration trajectory is within the limits at every instant, and neither the timing
    nor its certificate costs more at a larger L."""
    peaks = fit.derivative_bounds(control, (1, 2, 3))                         # each (N, d)
    limit = _limit_tensors(limits, control.dtype)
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


def trajectory_costs(timed: Timed, weights: RankingWeights = RankingWeights()) -> np.ndarray:
    """weights.duration * T + weights.length * path length + weights.jerk * normalised jerk,
    per trajectory (models.requests.RankingWeights); non-finite costs rank last."""
    T = timed.duration.double().numpy()
    t = np.linspace(0.0, 1.0, timed.q.shape[1])[None] * T[:, None]
    q = timed.q.double().numpy()
    with np.errstate(invalid="ignore", over="ignore"):
        cost = (weights.duration * T + weights.length * path_length(q)
                + weights.jerk * normalised_jerk(t, q, timed.jerk.double().numpy()))
    return np.where(np.isfinite(cost), cost, np.inf)


@dataclass(frozen=True)
class Verified:
    trajectories: tuple[TrajectoryResult, ...]  # in sample order
    order: np.ndarray  # ranking: valid by cost first, then invalid by cost
    collision_ms: float = 0.0  # Coal
    limits_ms: float = 0.0     # Ruckig

    @staticmethod
    def merged(batches: "list[Verified] | tuple[Verified, ...]") -> "Verified":
        """Several finished batches as one (in order), ranked together. Each batch's best was
        Ruckig-audited, so the merged best is too."""
        trajectories = tuple(t for b in batches for t in b.trajectories)
        costs = np.array([t.cost for t in trajectories], dtype=float)
        valid = np.array([t.valid for t in trajectories], dtype=bool)
        return Verified(trajectories, np.lexsort((costs, ~valid)), sum(b.collision_ms for b in batches),
                        sum(b.limits_ms for b in batches))


def verify_and_rank(robot: Robot, checker: CollisionChecker, timed: Timed, limits: DynamicLimits,
                    start: np.ndarray, goal: np.ndarray, source: Source = Source.FIELD,
                    ranking: RankingWeights = RankingWeights(), deadline: Deadline = NO_DEADLINE) -> Verified:
    q = timed.q.double().numpy()
    qd, qdd, qddd = timed.qd.double().numpy(), timed.qdd.double().numpy(), timed.jerk.double().numpy()
    T = timed.duration.double().numpy()
    dt = T / (q.shape[1] - 1)
    t0 = time.perf_counter()
    collision = checker.check(q)
    t1 = time.perf_counter()
    deadline.check()  # between Coal and Ruckig (models.budget)
    workspace_ok = positions_within_limits(robot, q)
    ends_ok = verify_endpoints(q, start, goal)
    # Ruckig's per-segment check runs for the candidates only (the others are invalid anyway and
    # keep the waypoint-state verdict), and not for those the timing certified: their segments
    # have the trajectory itself as a witness (limits.check_limits, segments_for / certified)
    candidates = collision.collision_free & workspace_ok & ends_ok
    certified = timed.certified.numpy()
    t2 = time.perf_counter()
    lim = check_limits(q, qd, qdd, dt, limits.velocity, limits.acceleration, limits.jerk,
                       segments_for=candidates, certified=certified)
    limits_ok, ratio, failing = lim.within_limits.copy(), lim.limit_ratio.copy(), lim.failing_segment.copy()
    costs = trajectory_costs(timed, ranking)
    valid = candidates & limits_ok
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
        valid[best] = limits_ok[best] = False
        ratio[best], failing[best] = audit.limit_ratio[0], audit.failing_segment[0]
    t3 = time.perf_counter()
    reports = trajectory_reports(collision, LimitReport(limits_ok, ratio, failing), workspace_ok, ends_ok)
    t_axes = [np.linspace(0.0, Ti, q.shape[1]) for Ti in T]
    trajectories = tuple(TrajectoryResult(float(T[i]), t_axes[i], q[i], qd[i], qdd[i], float(costs[i]), reports[i],
                                          source, qddd[i]) for i in range(q.shape[0]))
    order = np.lexsort((costs, ~valid))
    return Verified(trajectories, order, (t1 - t0) * 1e3, (t3 - t2) * 1e3)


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


@dataclass(frozen=True)
class FinishInputs:
    """What the finish needs besides the sampled channels: the query (robot, exact checker,
    start and goal), the fit operator for the samples' horizon, the obstacles for the polish
    (CPU float32), the dynamic limits, the requested length and duration, the polish."""

    robot: Robot
    checker: CollisionChecker
    fit: QuinticFit
    obstacles: ObstacleTensors | ClearanceField
    limits: DynamicLimits
    start: np.ndarray
    goal: np.ndarray
    length: int
    polish: PolishConfig
    duration: float | None = None
    source: Source = Source.FIELD  # the stage whose samples these are, stamped on every trajectory
    retime: RetimeConfig = RetimeConfig()
    smooth: SmoothConfig = SmoothConfig()
    ranking: RankingWeights = RankingWeights()
    deadline: Deadline = NO_DEADLINE  # checked between the stages and in the polish (models.budget)


def finish(channels: Channels, inputs: FinishInputs) -> tuple[Verified, StageTimings]:
    """fit -> polish -> time -> verify -> rank, shared by the learned planner and the baselines.
    The timings hold polish and verification (sampling 0: the caller's), total their sum."""
    robot, fit, start, goal = inputs.robot, inputs.fit, inputs.start, inputs.goal
    t0 = time.perf_counter()
    q = channels.q.double().clone()
    q[:, 0], q[:, -1] = torch.as_tensor(start), torch.as_tensor(goal)  # exact, not float32-rounded
    control = fit.fit(q, channels.qd.double(), channels.qdd.double())
    control[:, 0], control[:, -1] = q[:, 0], q[:, -1]  # S(0), S(1) are these control points exactly
    head, tail = control[:, :3], control[:, -3:]
    lower = torch.as_tensor(robot.lower, dtype=torch.float32)
    upper = torch.as_tensor(robot.upper, dtype=torch.float32)
    deadline = inputs.deadline
    control = polish(control.float(), fit, inputs.obstacles, robot.collision_radius, lower, upper,
                     inputs.polish, deadline).double()
    control[:, :3], control[:, -3:] = head, tail  # polish never moves these; keep their float64 values
    # A sample that left the workspace far behind (extreme guidance weights) or went non-finite
    # is pulled back to the straight line here: it is reported invalid-or-valid honestly by the
    # checks below instead of costing unbounded sub-steps or durations.
    control = sanitise(control, robot, start, goal)
    deadline.check()  # between the stages of the finish (models.budget)
    t_smooth = time.perf_counter()
    control = smooth_controls(control, fit, inputs.obstacles, robot.collision_radius, lower, upper, inputs.smooth)
    t_retime = time.perf_counter()
    deadline.check()
    # retimed along the path within the limits (models.retime); the original polygon is a
    # candidate, so no motion gets longer
    # a refit moves the path by millimetres: it must keep the clearance the smoothing kept
    guard = ClearanceGuard(fit, inputs.obstacles, robot.collision_radius, lower, upper, inputs.smooth.keep)
    required = guard.requirement(control) if inputs.retime.enabled else None
    control = retime_controls(fit, control, inputs.limits, lambda c: certified_duration(fit, c, inputs.limits),
                              inputs.retime, acceptable=lambda c: guard.keeps(c, required))
    deadline.check()
    timed = time_trajectories(fit, control, inputs.length, inputs.limits, inputs.duration)
    t1 = time.perf_counter()
    verified = verify_and_rank(robot, inputs.checker, timed, inputs.limits, start, goal, inputs.source,
                               inputs.ranking, deadline)
    t2 = time.perf_counter()
    polish_ms, smoothing_ms, timing_ms = (t_smooth - t0) * 1e3, (t_retime - t_smooth) * 1e3, (t1 - t_retime) * 1e3
    verification_ms = timing_ms + (t2 - t1) * 1e3
    return verified, StageTimings(polish=polish_ms, smoothing=smoothing_ms, verification=verification_ms,
                                  timing=timing_ms, collision=verified.collision_ms, limits=verified.limits_ms,
                                  total=polish_ms + smoothing_ms + verification_ms)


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


@lru_cache(maxsize=8)
def fit_for_horizon(horizon: int, n_ctrl: int = 32) -> QuinticFit:
    """One fit operator per (horizon, control points), built once (QuinticFit is immutable)."""
    return QuinticFit.build(horizon, n_ctrl)
