"""Evaluate a returned trajectory's spline between its waypoints, with numpy alone.

The service samples every trajectory from a clamped B-spline S over phase s in [0, 1] (degree
5) timed uniformly: q(t) = S(t / T), q' = S'(s) / T, q'' = S''(s) / T^2, q''' = S'''(s) / T^3.
It sends the spline's knots and control points (`Trajectory.spline`); this module evaluates
them (de Boor's algorithm, derivatives from the differenced control polygon), so a point
between two waypoints is the service's own curve, not an interpolation of its samples.
"""
from __future__ import annotations

import numpy as np

__all__ = ["evaluate", "derivative"]


def derivative(knots: np.ndarray, control: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The first derivative of a B-spline as a B-spline: (knots[1:-1], control (n - 1, d), degree - 1)."""
    span = knots[degree + 1:degree + len(control)] - knots[1:len(control)]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(span > 0, degree / np.where(span > 0, span, 1.0), 0.0)
    return knots[1:-1], scale[:, None] * np.diff(control, axis=0), degree - 1


def evaluate(knots: np.ndarray, control: np.ndarray, degree: int, s: np.ndarray) -> np.ndarray:
    """S(s) (K, d) at phases s (K,) inside the knots' range (de Boor, vectorised over s)."""
    n = len(control)
    s = np.asarray(s, dtype=np.float64)
    # the span k with knots[k] <= s < knots[k + 1]; the right end belongs to the last span
    k = np.clip(np.searchsorted(knots, s, side="right") - 1, degree, n - 1)
    d = np.stack([control[k - degree + j] for j in range(degree + 1)], axis=1)  # (K, degree + 1, dim)
    for r in range(1, degree + 1):
        for j in range(degree, r - 1, -1):
            left = knots[k - degree + j]
            right = knots[k + 1 + j - r]
            with np.errstate(divide="ignore", invalid="ignore"):
                alpha = np.where(right > left, (s - left) / np.where(right > left, right - left, 1.0), 0.0)
            d[:, j] = (1.0 - alpha)[:, None] * d[:, j - 1] + alpha[:, None] * d[:, j]
    return d[:, degree]
