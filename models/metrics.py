"""Trajectory quality measures of the benchmark tables (issue 3), defined once here.

All take numpy arrays; a batch is (N, L, d) with time stamps t (N, L) or phase s in [0, 1].

- smoothness: total variation of the velocity, sum_k |qd_{k+1} - qd_k| (m/s; ~ int |qdd| dt,
  so independent of L for smooth trajectories); lower is smoother. MPD's definition.
- mean squared jerk: (1/T) int |q'''|^2 dt, the jerk taken as the finite difference of qdd.
- integration error: per axis, |romb(qd) - (q(end) - q(0))|, Romberg quadrature
  (scipy.integrate.romb) of the velocity channel over a 2^k + 1 resampling (quintic
  interpolating spline). Raw output and final trajectory are measured on the same L samples,
  so the final figure is the quadrature floor at that resolution (~1e-3 m at L = 64, ~1e-7 m
  at L = 257 for a rest-to-rest quintic).
- normalised jerk: sqrt(T^5 / (2 D^2) int |jerk|^2 dt), D the path length: dimensionless and
  free of the duration and the size of the motion (a minimum-jerk rest-to-rest straight
  line has sqrt(360) ~ 19.0 whatever its length and duration); lower is smoother.
- path length: sum_k |q_{k+1} - q_k|.
- diversity: mean per-waypoint variance across the batch (sum over axes), and in 2-D the
  number of distinct homotopy classes: trajectories closed by the straight line from goal
  back to start, classed by their winding numbers around every obstacle centre.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import romb
from scipy.interpolate import make_interp_spline


def smoothness(qd: np.ndarray) -> np.ndarray:
    """(N, L, d) velocities -> (N,) total variation of the velocity."""
    return np.linalg.norm(np.diff(qd, axis=1), axis=-1).sum(axis=1)


def mean_squared_jerk(t: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """(N, L) times and (N, L, d) accelerations -> (N,) (1/T) int |jerk|^2 dt (trapezoid)."""
    dt = np.diff(t, axis=1)
    jerk = np.diff(qdd, axis=1) / dt[..., None]
    sq = (jerk ** 2).sum(axis=-1)
    return (sq * dt).sum(axis=1) / (t[:, -1] - t[:, 0])


def normalised_jerk(t: np.ndarray, q: np.ndarray, jerk: np.ndarray) -> np.ndarray:
    """(N, L) times, (N, L, d) positions and jerks -> (N,) sqrt(T^5 / (2 D^2) int |jerk|^2 dt)
    (trapezoid; D the polyline length of q). One trajectory ((L,), (L, d)) -> (1,)."""
    t, q, jerk = np.atleast_2d(t), np.asarray(q, dtype=float), np.asarray(jerk, dtype=float)
    if q.ndim == 2:
        q, jerk = q[None], jerk[None]
    sq = (jerk ** 2).sum(axis=-1)
    integral = (0.5 * (sq[:, 1:] + sq[:, :-1]) * np.diff(t, axis=1)).sum(axis=1)
    T = t[:, -1] - t[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(T ** 5 / (2.0 * path_length(q) ** 2) * integral)


def path_length(q: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(q, axis=1), axis=-1).sum(axis=1)


def integration_error(x: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Per axis |int qd dx - (q[-1] - q[0])| (N, d), with x (L,) or (N, L) the time or phase
    axis; qd is resampled by a quintic interpolating spline onto 2^k + 1 >= L points for `romb`."""
    n, length, _ = qd.shape
    x = np.broadcast_to(np.asarray(x, dtype=float), (n, length))
    k = max(1, math.ceil(math.log2(length - 1)))
    errors = np.empty((n, qd.shape[-1]))
    for i in range(n):  # one spline per trajectory (different time axes); not a hot path
        fine = np.linspace(x[i, 0], x[i, -1], 2 ** k + 1)
        integral = romb(make_interp_spline(x[i], qd[i], k=5, axis=0)(fine), dx=fine[1] - fine[0], axis=0)
        errors[i] = np.abs(integral - (q[i, -1] - q[i, 0]))
    return errors


def waypoint_variance(q: np.ndarray) -> float:
    """Mean over waypoints of the across-batch variance, summed over axes (0 for one sample)."""
    if len(q) < 2:
        return 0.0
    return float(q.var(axis=0).sum(axis=-1).mean())


def winding_numbers(q: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N, L, 2) paths closed by the straight segment back to the start, (M, 2) points ->
    (N, M) integer winding numbers."""
    closed = np.concatenate([q, q[:, :1]], axis=1)  # (N, L + 1, 2)
    rel = closed[:, :, None, :] - centres[None, None]  # (N, L + 1, M, 2)
    angle = np.arctan2(rel[..., 1], rel[..., 0])
    turn = np.diff(angle, axis=1)
    turn = (turn + np.pi) % (2 * np.pi) - np.pi
    return np.rint(turn.sum(axis=1) / (2 * np.pi)).astype(int)


def homotopy_classes(q: np.ndarray, centres: np.ndarray) -> int:
    """Distinct winding-number signatures among 2-D paths (0 for none, 1 if no obstacles)."""
    if len(q) == 0:
        return 0
    if len(centres) == 0 or q.shape[-1] != 2:
        return 1
    return len({tuple(row) for row in winding_numbers(q, np.asarray(centres, dtype=float)[:, :2])})
