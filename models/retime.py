"""Retiming along the path (ARCHITECTURE.md §5, step 2): non-uniform time scaling of the fitted
quintic within the velocity and acceleration limits, made jerk-limited by a refit and the
uniform timing's certificate.

Uniform time scaling lets the slowest instant (a sharp turn, the start) set the pace of the
whole motion. Here, batched over the trajectories:

1. Time-optimal path parametrisation (TOPP by reachability, the algorithm `toppra` solves
   with an LP per grid point; here closed-form, because joint velocity and acceleration
   limits are boxes): on a grid of M phase intervals, x = sdot^2 is capped by the
   velocity limits and by the acceleration limits' maximum velocity curve, a backward pass
   computes the controllable sets (reach rest at the goal), a forward pass accelerates as
   hard as they allow from rest at the start. Acceleration limits are tightened by
   `acceleration_fraction` so the jerk limit has room.
2. Resample the path at uniform times of that profile and refit a rest-to-rest quintic in
   normalised time (same control-point count), so the result is again a QuinticFit control
   polygon: the finish's uniform timing (finish.time_trajectories) then certifies it within
   velocity, acceleration and jerk at every instant, stretching it where the refit's jerk
   asks for more time.

The profile is then slowed where the refit's jerk is over the limit (the path's own jerk term
grows as sdot^3) and recomputed, `jerk_iterations` times. Candidates (acceleration fractions
x smoothing widths) go through as one batch, and each trajectory keeps the one whose
certified duration is shortest; the original polygon (uniform timing) is among them, so
retiming never lengthens a motion. The refit path differs from the original by the fit's
residual; Coal verifies the path that is returned, as for every trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .deadline import NO_DEADLINE, Deadline
from .splines import QuinticFit, rest_to_rest_projection

__all__ = ["RetimeConfig", "optimal_profile", "retime_controls"]

FINE_PATH = 513  # phase samples of the path, reparametrised by arc length
SMOOTHING_PASSES = 2  # moving averages of the profile: continuous sddot and phase jerk
DURATION_CHUNK = 64  # polygons per certified-duration call, the deadline checked between them


@dataclass(frozen=True)
class RetimeConfig:
    grid: int = 128                # arc-length intervals of the TOPP grid
    samples: int = 96              # uniform time samples the refit sees
    acceleration_fractions: tuple[float, ...] = (1.0,)
    smoothing_widths: tuple[float, ...] = (0.75,)  # x (a_max / j_max)
    jerk_iterations: int = 2       # profiles slowed where the refit's jerk is over the limit
    jerk_spread: int = 3           # grid points either side that the slowdown covers
    enabled: bool = True


def optimal_profile(d1: np.ndarray, d2: np.ndarray, v_max: np.ndarray, a_max: np.ndarray,
                    x_cap: np.ndarray | None = None) -> np.ndarray:
    """Time-optimal x = sdot^2 (N, M + 1) on a uniform phase grid, rest to rest.

    d1, d2: (N, M + 1, d) phase derivatives at the grid points; v_max (d,), a_max (d,) or (N, 1, d).
    With u = sddot on each interval, q' = S' sdot and q'' = S' u + S'' x; per axis the
    acceleration box is  -A_j - c_j x <= u <= A_j - c_j x  (A_j = a_j / |S'_j|,
    c_j = S''_j / S'_j), and axes with S'_j ~ 0 only cap x <= a_j / |S''_j|. `x_cap` (N, M + 1)
    caps x further (the jerk's, from retime_candidates)."""
    n, points, _ = d1.shape
    delta = 1.0 / (points - 1)
    tiny = 1e-12
    moving = np.abs(d1) > 1e-9
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x_vel = np.where(moving, (v_max / np.abs(d1)) ** 2, np.inf).min(axis=2)
        A = np.where(moving, a_max / np.abs(d1), np.inf)                       # (N, P, d)
        c = np.where(moving, d2 / np.where(moving, d1, 1.0), 0.0)
        # still axes: |S''_j| x <= a_j
        x_still = np.where(~moving & (np.abs(d2) > tiny), a_max / np.abs(d2), np.inf).min(axis=2)
        # maximum velocity curve: every lower bound below every upper bound, pairwise
        gap = c[..., None, :] - c[..., :, None]                                # c_k - c_j, (N, P, j, k)
        bound = (A[..., :, None] + A[..., None, :]) / gap
        x_acc = np.where(gap > tiny, bound, np.inf).min(axis=(2, 3))
    x_max = np.minimum(np.minimum(x_vel, x_acc), x_still)
    if x_cap is not None:
        x_max = np.minimum(x_max, x_cap)
    x_max[:, 0] = x_max[:, -1] = 0.0
    # The passes step along the grid, so everything that does not depend on the previous step
    # is computed for all steps at once, grid-major (each step's slice contiguous); an axis
    # with no acceleration bound (S'_j ~ 0) contributes +inf to each minimum.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        bounded = np.isfinite(A)
        slope = 1.0 - 2.0 * delta * c
        usable = bounded & (slope > tiny)
        back_offset = np.where(usable, 2.0 * delta * A, np.inf).transpose(1, 0, 2).copy()     # (P, N, d)
        back_scale = np.where(usable, 1.0 / np.where(usable, slope, 1.0), 1.0).transpose(1, 0, 2).copy()
        fwd_offset = np.where(bounded, A, np.inf).transpose(1, 0, 2).copy()
        fwd_slope = np.where(bounded, c, 0.0).transpose(1, 0, 2).copy()
    x_max_t = np.ascontiguousarray(x_max.T)
    step = 2.0 * delta

    # backward: largest x_i from which some admissible u reaches x_{i+1} <= K_{i+1}
    K = np.empty((points, n))
    K[-1] = 0.0
    for i in range(points - 2, -1, -1):
        cap = ((K[i + 1][:, None] + back_offset[i]) * back_scale[i]).min(axis=1)
        np.minimum(x_max_t[i], cap, out=K[i])
    # forward: from rest, the largest admissible u that stays controllable
    x = np.empty((points, n))
    x[0] = 0.0
    for i in range(points - 1):
        u_max = (fwd_offset[i] - fwd_slope[i] * x[i][:, None]).min(axis=1)
        np.clip(x[i] + step * u_max, 0.0, K[i + 1], out=x[i + 1])
    return np.ascontiguousarray(x.T)


def profile_times(x: np.ndarray) -> np.ndarray:
    """Times (N, M + 1) at the grid points of the profile x = sdot^2 (constant sddot per interval)."""
    delta = 1.0 / (x.shape[1] - 1)
    root = np.sqrt(np.maximum(x, 0.0))
    with np.errstate(divide="ignore"):
        step = 2.0 * delta / np.maximum(root[:, 1:] + root[:, :-1], 1e-12)
    return np.concatenate([np.zeros((x.shape[0], 1)), np.cumsum(step, axis=1)], axis=1)


def batched_interp(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Row-wise np.interp, clamped at the ends: x (N, K), xp (N, M) non-decreasing, fp (N, M)
    or (N, M, d). One searchsorted over rows shifted apart instead of a loop over rows."""
    n, m = xp.shape
    low = min(float(xp.min()), float(x.min()))
    span = max(float(xp.max()), float(x.max())) - low + 1.0
    rows = np.arange(n)[:, None]
    shift = rows * span - low
    idx = np.searchsorted((xp + shift).ravel(), (x + shift).ravel(), side="right").reshape(x.shape) - 1 - rows * m
    idx = np.clip(idx, 0, m - 2)
    x0, x1 = np.take_along_axis(xp, idx, 1), np.take_along_axis(xp, idx + 1, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.clip(np.where(x1 > x0, (x - x0) / (x1 - x0), 0.0), 0.0, 1.0)
    if fp.ndim == 3:
        f0, f1, w = fp[rows, idx], fp[rows, idx + 1], w[..., None]
    else:
        f0, f1 = np.take_along_axis(fp, idx, 1), np.take_along_axis(fp, idx + 1, 1)
    return (1.0 - w) * f0 + w * f1


def _moving_average(s: np.ndarray, window: np.ndarray) -> np.ndarray:
    """Centred moving average of each row of s (N, S) over `window` (N,) samples, with the
    phase at rest (0) before and (1) after."""
    n, steps = s.shape
    pad = int(window.max())
    padded = np.concatenate([np.zeros((n, pad)), s, np.ones((n, pad))], axis=1)
    csum = np.concatenate([np.zeros((n, 1)), np.cumsum(padded, axis=1)], axis=1)
    lo = pad - window[:, None] // 2 + np.arange(steps)[None]
    return (np.take_along_axis(csum, lo + window[:, None], 1) - np.take_along_axis(csum, lo, 1)) / window[:, None]


def smoothed_phase(times: np.ndarray, width: np.ndarray, samples: int, steps: int = 256) -> np.ndarray:
    """Phase s(t) (N, samples) at uniform times of each smoothed profile.

    The profile's s(t) (piecewise quadratic: bang-bang sddot) is averaged SMOOTHING_PASSES
    times over a moving window of `width` (N,) seconds, at rest before 0 and after its end:
    the averages of a monotone function stay monotone, sddot becomes continuous and the
    phase jerk is bounded by max|sddot| / width. Each average lengthens the motion by
    `width`."""
    n, points = times.shape
    s_grid = np.broadcast_to(np.linspace(0.0, 1.0, points), (n, points))
    total = times[:, -1] + SMOOTHING_PASSES * width
    h = total / (steps - 1)
    t = np.arange(steps)[None] * h[:, None] - 0.5 * SMOOTHING_PASSES * width[:, None]
    s = batched_interp(t, times, s_grid)
    window = np.maximum(1, np.rint(width / h)).astype(np.int64)
    for _ in range(SMOOTHING_PASSES):
        s = _moving_average(s, window)
    s = np.clip(s, 0.0, 1.0)
    s[:, 0], s[:, -1] = 0.0, 1.0
    t_out = np.linspace(0.0, 1.0, samples)[None] * total[:, None]
    return batched_interp(t_out, np.arange(steps)[None] * h[:, None], s)


class ArcLengthPath:
    """The paths (N, F, d) sampled finely in phase, reparametrised by normalised arc length
    sigma in [0, 1]: the TOPP grid is uniform in sigma, so the path's own phase speed, which
    vanishes at rest-to-rest ends (S - S(0) ~ s^3), does not make the grid singular."""

    def __init__(self, points: np.ndarray):
        self.points = points
        chords = np.linalg.norm(np.diff(points, axis=1), axis=-1)
        self.length = chords.sum(axis=1)                                          # (N,)
        cumulative = np.concatenate([np.zeros((len(points), 1)), np.cumsum(chords, axis=1)], axis=1)
        self.sigma = cumulative / np.maximum(self.length, 1e-12)[:, None]         # (N, F), monotone

    def tiled(self, copies: int) -> "ArcLengthPath":
        """The same paths `copies` times over (candidates of one batch), without recomputing."""
        out = object.__new__(ArcLengthPath)
        out.points, out.length, out.sigma = (np.tile(a, (copies,) + (1,) * (a.ndim - 1))
                                             for a in (self.points, self.length, self.sigma))
        return out

    def at(self, sigma: np.ndarray) -> np.ndarray:
        """Positions (N, K, d) at normalised arc lengths (N, K) (linear between samples)."""
        return batched_interp(sigma, self.sigma, self.points)

    def derivatives(self, points: int) -> tuple[np.ndarray, np.ndarray]:
        """dq/dsigma and d2q/dsigma2 (N, points, d) on a uniform sigma grid (finite differences)."""
        grid = np.linspace(0.0, 1.0, points)
        q = self.at(np.broadcast_to(grid, (len(self.points), points)))
        d1 = np.gradient(q, grid, axis=1)
        return d1, np.gradient(d1, grid, axis=1)


def _refit(control: np.ndarray, path: ArcLengthPath, sigma: np.ndarray) -> np.ndarray:
    """The path at the arc lengths (N, samples) (uniform times of a profile), refitted as a
    rest-to-rest quintic in normalised time with the same number of control points."""
    n, n_ctrl, d = control.shape
    samples = sigma.shape[1]
    y = path.at(sigma)
    _, pinv, start_sum, goal_sum = rest_to_rest_projection(samples, n_ctrl)
    start, goal = control[:, :1], control[:, -1:]
    rhs = y - start_sum[None, :, None] * start - goal_sum[None, :, None] * goal
    free = np.matmul(pinv, rhs)
    return np.concatenate([np.repeat(start, 3, axis=1), free, np.repeat(goal, 3, axis=1)], axis=1)


def retime_candidates(fit: QuinticFit, control: torch.Tensor, v_max: np.ndarray, a_max: np.ndarray,
                      j_max: np.ndarray, config: RetimeConfig, deadline: Deadline = NO_DEADLINE) -> list[torch.Tensor]:
    """Control polygons (each (N, n_ctrl, d) float64) retimed at each (acceleration fraction,
    smoothing width); paths of (nearly) zero length keep their polygon. All candidates go
    through the passes as one batch (the passes' cost is per grid step, not per row)."""
    c = control.double().numpy()
    n = c.shape[0]
    like = torch.empty(0, dtype=torch.float64)
    path = ArcLengthPath(np.matmul(fit.basis(FINE_PATH, 0, like).numpy(), c))
    d1, d2 = path.derivatives(config.grid + 1)
    rise = float(np.max(a_max / j_max))  # the time the jerk limit needs to build up full acceleration
    options = [(f, w) for f in config.acceleration_fractions for w in config.smoothing_widths]
    k = len(options)
    fraction = np.repeat([f for f, _ in options], n)                            # (K N,)
    width = np.repeat([w * rise for _, w in options], n)
    d1k, d2k = np.tile(d1, (k, 1, 1)), np.tile(d2, (k, 1, 1))
    ck = np.tile(c, (k, 1, 1))
    pathk = path.tiled(k)
    a_rows = fraction[:, None, None] * a_max
    grid = np.linspace(0.0, 1.0, config.grid + 1)
    jerk_basis = fit.basis(config.samples, 3, like).numpy()
    x_cap = None
    unusable = np.zeros(len(ck), dtype=bool)  # rows whose profile is not finite keep their polygon
    for _ in range(config.jerk_iterations + 1):
        deadline.check()  # between the passes (models.budget)
        x = optimal_profile(d1k, d2k, v_max, a_rows, x_cap)
        times = profile_times(x)
        bad = ~np.isfinite(times).all(axis=1) | ~(times[:, -1] > 0)
        unusable |= bad
        times[bad] = np.linspace(0.0, 1.0, times.shape[1])
        sigma = smoothed_phase(times, width, config.samples)
        refit = _refit(ck, pathk, sigma)
        # where the refit's jerk (at the profile's own duration) is over the limit, the next
        # profile is slower there: the path's own jerk term scales as sdot^3
        total = times[:, -1] + SMOOTHING_PASSES * width
        jerk = np.abs(np.matmul(jerk_basis, refit)) / total[:, None, None] ** 3
        over = (jerk / j_max).max(axis=2)                                       # (K N, samples)
        over = np.where(np.isfinite(over), over, 1e6)
        over_on_grid = _spread(batched_interp(np.broadcast_to(grid, (len(over), len(grid))), sigma, over),
                               config.jerk_spread)
        x_cap = x * np.minimum(1.0, 0.95 * np.maximum(over_on_grid, 1e-12) ** (-2.0 / 3.0))
    keep = np.tile(path.length < 1e-9, k) | unusable | ~np.isfinite(refit).all(axis=(1, 2))
    refit[keep] = ck[keep]
    return [torch.from_numpy(refit[i * n:(i + 1) * n]) for i in range(k)]


def _spread(values: np.ndarray, radius: int) -> np.ndarray:
    """Running maximum over +-radius grid points (N, P)."""
    out = values.copy()
    for k in range(1, radius + 1):
        out[:, k:] = np.maximum(out[:, k:], values[:, :-k])
        out[:, :-k] = np.maximum(out[:, :-k], values[:, k:])
    return out


def retime_controls(fit: QuinticFit, control: torch.Tensor, limits, duration_of, config: RetimeConfig = RetimeConfig(),
                    acceptable=None, deadline: Deadline = NO_DEADLINE) -> torch.Tensor:
    """Per trajectory, the candidate polygon (the original among them) whose certified
    duration `duration_of(polygons) -> (N,)` is shortest. `limits`: the finish's
    DynamicLimits. `acceptable(candidates (C, N, n, d)) -> (C, N) bool` rules refits out
    (the finish's: no closer to the obstacles than the curve they replace, models.smooth).
    The deadline is checked between the passes and before each batched judgement."""
    control = control.double()
    if not config.enabled:
        return control
    v_max = np.asarray(limits.velocity, dtype=float)
    a_max = np.asarray(limits.acceleration, dtype=float)
    j_max = np.asarray(limits.jerk, dtype=float)
    with np.errstate(all="ignore"):
        rise = a_max / j_max
    if not (np.all(np.isfinite(rise)) and np.all(np.isfinite(v_max)) and float(np.max(rise)) < 1e3
            and bool(torch.isfinite(control).all())):
        return control  # limits no motion could use (validated > 0, but 1e-300 or 1e300): uniform timing
    with np.errstate(all="ignore"):
        candidates = retime_candidates(fit, control, v_max, a_max, j_max, config, deadline)
    options = [control, *candidates]
    stacked = torch.stack(options)                                            # (C, N, n, d)
    parts = []
    for part in stacked.flatten(0, 1).split(DURATION_CHUNK):  # the peak bounds: seconds for a large batch
        deadline.check()
        parts.append(duration_of(part))
    durations = torch.cat(parts).reshape(stacked.shape[:2])
    finite = torch.isfinite(stacked).all(dim=(2, 3))
    if acceptable is not None:
        deadline.check()
        finite[1:] &= acceptable(stacked[1:])
    durations = torch.where(finite, durations, torch.full_like(durations, float("inf")))
    choice = durations.argmin(dim=0)
    chosen = stacked[choice, torch.arange(control.shape[0])]
    return chosen
