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
from .collision import CollisionChecker, CollisionReport
from .distance_grid import ClearanceField
from .limits import LimitReport, check_limits
from .polish import PolishConfig, polish
from .metrics import normalised_jerk, path_length
from .requests import Channels, RankingWeights, ReturnMode, Source, Spline, StageTimings, TrajectoryResult
from .resolve import DynamicLimits, check_fixed_rate_size
from .retime import RetimeConfig, retime_controls
from .smooth import ClearanceGuard, SmoothConfig, smooth_controls
from .robots import Robot
from .scenes import ObstacleTensors
from .splines import DEGREE, QuinticFit, fixed_rate_steps, minimum_duration
from .verify import positions_within_limits, trajectory_reports, verify_endpoints

# Relative slack on the minimum duration, so the certificate survives float64 rounding.
CERTIFICATE_TOLERANCE = 1e-9
CHECK_POINTS = 64  # the default length: at a fixed rate Coal checks the curve at least this densely


@dataclass(frozen=True)
class Timed:
    """A timed batch at the requested length: durations (N,), q/qd/qdd/jerk (N, L, d).

    certified (N,) bool: the continuous trajectory is proven within the velocity,
    acceleration and jerk limits at every instant (sound peak bounds,
    QuinticFit.derivative_bounds), so between any two of its waypoints the trajectory itself
    is a motion within the limits lasting exactly dt.

    t (N, L): each waypoint's time; points (N,): how many of the L waypoints are the
    trajectory's own. At a fixed rate (`step`, s) the durations are whole multiples of it and
    a shorter trajectory is padded at rest at its goal (its t stays at its duration), so the
    whole batch shares one time step; otherwise every trajectory has all L, evenly spaced.
    control (N, n, d), knots: the timed curves (q(t) = S(t / duration), degree 5)."""

    duration: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    jerk: torch.Tensor
    certified: torch.Tensor
    t: torch.Tensor
    points: np.ndarray
    control: torch.Tensor
    knots: tuple[float, ...]
    step: float | None = None
    # (N, M, d) at a fixed rate, the curve at >= CHECK_POINTS evenly spaced phases: Coal judges
    # it as well as the returned points, since a coarse dt leaves a handful of points whose
    # chords are not the motion; None otherwise
    check_q: torch.Tensor | None = None


def _limit_tensors(limits: DynamicLimits, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return tuple(torch.as_tensor(v, dtype=dtype) for v in (limits.velocity, limits.acceleration, limits.jerk))


def certified_duration(fit: QuinticFit, control: torch.Tensor, limits: DynamicLimits) -> torch.Tensor:
    """The shortest uniform-timing duration (N,) that the peak bounds prove within the limits."""
    peaks = fit.derivative_bounds(control, (1, 2, 3))
    limit = _limit_tensors(limits, control.dtype)
    return minimum_duration(*(p[:, None, :] for p in peaks), *limit) * (1.0 + CERTIFICATE_TOLERANCE)


def time_trajectories(fit: QuinticFit, control: torch.Tensor, length: int, limits: DynamicLimits,
                      duration: float | None, dt: float | None = None) -> Timed:
    """Shortest duration within the limits (or the requested one), evaluated at `length`, or
    at the fixed rate `dt` (s): then each duration is rounded up to whole dt steps and the
    trajectory evaluated at every step, the last point at its duration.

    Timed on sound peak bounds of the phase derivatives, not on a sampled grid: the
    minimum-duration trajectory is within the limits at every instant, and neither the timing
    nor its certificate costs more at a larger L."""
    peaks = fit.derivative_bounds(control, (1, 2, 3))                         # each (N, d)
    limit = _limit_tensors(limits, control.dtype)
    n = control.shape[0]
    if duration is None:
        T = minimum_duration(*(p[:, None, :] for p in peaks), *limit) * (1.0 + CERTIFICATE_TOLERANCE)
    else:
        T = torch.full((n,), float(duration), dtype=control.dtype)
    if dt is not None:
        steps = fixed_rate_steps(T, dt)
        check_fixed_rate_size(n, int(steps.max()) + 1, dt, float((steps * dt).max()))
        T = steps * dt
    certified = torch.ones(n, dtype=torch.bool)
    for k, (peak, lim) in enumerate(zip(peaks, limit), start=1):
        certified &= (peak / T[:, None] ** k <= lim).all(dim=1)
    if dt is None:
        s0, s1, s2, s3 = fit.evaluate(control, length, (0, 1, 2, 3))
        t = torch.linspace(0.0, 1.0, length, dtype=control.dtype)[None] * T[:, None]
        points = np.full(n, length)
    else:
        points = steps.long().numpy() + 1
        s0, s1, s2, s3 = fit.evaluate_steps(control, points - 1, (0, 1, 2, 3))
        t = torch.minimum(torch.arange(s0.shape[1], dtype=control.dtype)[None] * dt, T[:, None])
    Tc = T[:, None, None]
    # at a fixed rate the returned points are on the curve, evenly spaced in time (the last at T);
    # Coal also checks the curve at the default length or more, as densely as the longest answer
    check_q = None if dt is None else fit.evaluate(control, max(CHECK_POINTS, s0.shape[1]), (0,))[0]
    return Timed(T, s0, s1 / Tc, s2 / Tc**2, s3 / Tc**3, certified, t, points, control, fit.knots, dt, check_q)


def trajectory_costs(timed: Timed, weights: RankingWeights = RankingWeights()) -> np.ndarray:
    """weights.duration * T + weights.length * path length + weights.jerk * normalised jerk,
    per trajectory (models.requests.RankingWeights); non-finite costs rank last. A fixed-rate
    batch's padding adds nothing: no length, and no time to integrate the jerk over."""
    T = timed.duration.double().numpy()
    t = timed.t.double().numpy()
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


def _with_curve(points: CollisionReport, curve: CollisionReport, timed: Timed) -> CollisionReport:
    """The returned points' report joined with the curve's (at a fixed rate): free only if both
    are, the smaller clearance; a collision only the curve saw is placed in the returned
    segment that holds its phase."""
    steps = np.maximum(timed.points - 1, 1)
    m = timed.check_q.shape[1] - 1
    curve_segment = np.minimum(np.floor(np.maximum(curve.first_collision, 0) / m * steps), steps - 1).astype(np.int64)
    first = np.where(points.first_collision >= 0, points.first_collision,
                     np.where(curve.first_collision >= 0, curve_segment, -1))
    return CollisionReport(points.collision_free & curve.collision_free,
                           np.minimum(points.min_clearance, curve.min_clearance), first)


def verify_and_rank(robot: Robot, checker: CollisionChecker, timed: Timed, limits: DynamicLimits,
                    start: np.ndarray, goal: np.ndarray, source: Source = Source.FIELD,
                    ranking: RankingWeights = RankingWeights(), deadline: Deadline = NO_DEADLINE) -> Verified:
    q = timed.q.double().numpy()
    qd, qdd, qddd = timed.qd.double().numpy(), timed.qdd.double().numpy(), timed.jerk.double().numpy()
    T = timed.duration.double().numpy()
    dt = np.full_like(T, timed.step) if timed.step is not None else T / (q.shape[1] - 1)
    t0 = time.perf_counter()
    collision = checker.check(q, deadline)
    if timed.check_q is not None:
        collision = _with_curve(collision, checker.check(timed.check_q.double().numpy(), deadline), timed)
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
                       segments_for=candidates, certified=certified, deadline=deadline)
    limits_ok, ratio, failing = lim.within_limits.copy(), lim.limit_ratio.copy(), lim.failing_segment.copy()
    costs = trajectory_costs(timed, ranking)
    valid = candidates & limits_ok
    # Ruckig still checks every segment of the best certified trajectory, so what the service
    # ranks first is Ruckig-verified whatever the certificate says (one trajectory: ~1 ms at L = 256)
    while True:
        deadline.check()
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
    t_axes, points = timed.t.double().numpy(), timed.points
    knots, control = np.asarray(timed.knots), timed.control.double().numpy()
    trajectories = tuple(TrajectoryResult(float(T[i]), t_axes[i, :m], q[i, :m], qd[i, :m], qdd[i, :m], float(costs[i]),
                                          reports[i], source, qddd[i, :m], Spline(DEGREE, knots, control[i]))
                         for i, m in enumerate(points.tolist()))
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
    goal: np.ndarray  # (d,), or (N, d): each trajectory's own (a pose goal's IK solutions)
    length: int
    polish: PolishConfig
    duration: float | None = None
    source: Source = Source.FIELD  # the stage whose samples these are, stamped on every trajectory
    dt: float | None = None  # s: a fixed rate instead of `length` points (time_trajectories)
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
    guard = ClearanceGuard(fit, inputs.obstacles, robot.collision_radius, lower, upper, inputs.smooth.keep,
                           inputs.smooth.dense, deadline)
    hopeful = slice(None)
    if inputs.smooth.enabled or inputs.retime.enabled:
        gap, inside = guard.measure(control)
        # A curve still this deep inside an obstacle after the polish is one Coal rejects: it
        # keeps its polished shape and uniform timing (and is verified like every other)
        keep = gap.amin(dim=1) >= -hopeless_depth(robot)
        if not bool(keep.all()):
            hopeful = keep.nonzero().squeeze(1)
            gap, inside = gap[hopeful], inside[hopeful]
        if len(gap):
            control[hopeful] = smooth_controls(control[hopeful], fit, inputs.obstacles, robot.collision_radius, lower,
                                               upper, inputs.smooth, deadline, measured=(gap, inside))
    t_retime = time.perf_counter()
    deadline.check()
    # retimed along the path within the limits (models.retime); the original polygon is a
    # candidate, so no motion gets longer. A refit moves the path by millimetres: it must keep
    # the clearance the smoothing kept
    if inputs.retime.enabled and len(control[hopeful]):
        polygons = control[hopeful]
        required = guard.requirement(polygons, None if inputs.smooth.enabled else (gap, inside))
        control[hopeful] = retime_controls(fit, polygons, inputs.limits,
                                           lambda c: certified_duration(fit, c, inputs.limits), inputs.retime,
                                           acceptable=lambda c: guard.keeps(c, required), deadline=deadline)
    deadline.check()
    timed = time_trajectories(fit, control, inputs.length, inputs.limits, inputs.duration, inputs.dt)
    t1 = time.perf_counter()
    verified = verify_and_rank(robot, inputs.checker, timed, inputs.limits, start, goal, inputs.source,
                               inputs.ranking, deadline)
    t2 = time.perf_counter()
    polish_ms, smoothing_ms, timing_ms = (t_smooth - t0) * 1e3, (t_retime - t_smooth) * 1e3, (t1 - t_retime) * 1e3
    verification_ms = timing_ms + (t2 - t1) * 1e3
    return verified, StageTimings(polish=polish_ms, smoothing=smoothing_ms, verification=verification_ms,
                                  timing=timing_ms, collision=verified.collision_ms, limits=verified.limits_ms,
                                  total=polish_ms + smoothing_ms + verification_ms)


# How deep (m) the polish's own clearance may still put a curve inside an obstacle before the
# finish stops smoothing and retiming it. Measured against Coal's verdicts (runs of 20 dense2d
# and maze2d queries, 8 of shelf + extra and cage): for a point, at 5 mm (the distance grid's
# cell) no flagged curve was valid, and 60-100% of the invalid ones were flagged; the arm's
# covering spheres reach ~2 cm beyond its meshes (at 1 cm, a quarter of cage's flagged curves
# were valid), at 3 cm none was and 63% of the invalid were flagged.
HOPELESS_DEPTH_POINT = 0.005
HOPELESS_DEPTH_ARM = 0.03


def hopeless_depth(robot: Robot) -> float:
    return HOPELESS_DEPTH_POINT if robot.is_point else HOPELESS_DEPTH_ARM


def sanitise(control: torch.Tensor, robot: Robot, start: np.ndarray, goal: np.ndarray, slack: float = 1.0) -> torch.Tensor:
    """Replace control polygons that are non-finite or reach further than `slack` x the
    workspace extent outside the limits by the straight start-goal line (same endpoints;
    goal (d,) or one per polygon (N, d))."""
    lower = torch.as_tensor(robot.lower, dtype=control.dtype)
    upper = torch.as_tensor(robot.upper, dtype=control.dtype)
    extent = upper - lower
    bad = ~torch.isfinite(control).all(dim=(1, 2)) | ((control < lower - slack * extent) |
                                                       (control > upper + slack * extent)).any(dim=(1, 2))
    if not bool(bad.any()):
        return control
    s = torch.linspace(0.0, 1.0, control.shape[1], dtype=control.dtype)[:, None]
    begin = torch.as_tensor(start, dtype=control.dtype)
    end = torch.as_tensor(goal, dtype=control.dtype).expand(control.shape[0], -1)  # a goal per row
    line = begin + s * (end - begin)[:, None]                                     # (N, n, d)
    control = control.clone()
    control[bad] = line[bad]
    return control


@lru_cache(maxsize=8)
def fit_for_horizon(horizon: int, n_ctrl: int = 32) -> QuinticFit:
    """One fit operator per (horizon, control points), built once (QuinticFit is immutable)."""
    return QuinticFit.build(horizon, n_ctrl)
