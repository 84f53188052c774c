"""Motion time and smoothness of the service benchmark's rows (bench/service_benchmark.py):
the best trajectory's duration, that duration against the time-optimal velocity +
acceleration timing of its own path (toppra), and its normalised jerk
(flowmp.models.metrics.normalised_jerk), each a median over the queries whose best
trajectory is valid. Also the quintic smoothing put after OMPL, with its exact jerk."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
import torch

from flowmp.models.baselines.ompl_rrt import resample_path
from flowmp.models.metrics import normalised_jerk
from flowmp.models.resolve import DynamicLimits
from flowmp.models.splines import minimum_duration, via_point_operators

logging.getLogger("toppra").setLevel(logging.WARNING)
TOPPRA_GRIDPOINTS = 201


def toppra_duration(q: np.ndarray, limits: DynamicLimits) -> float:
    """Time-optimal duration of the path through the waypoints q (L, d) (a cubic spline over
    an even phase) within the velocity and acceleration limits, rest to rest; nan where
    toppra fails on the path."""
    q = np.asarray(q, dtype=float)
    v, a = np.asarray(limits.velocity, dtype=float), np.asarray(limits.acceleration, dtype=float)
    try:
        path = toppra.SplineInterpolator(np.linspace(0.0, 1.0, len(q)), q)
        constraints = [toppra.constraint.JointVelocityConstraint(np.stack([-v, v], 1)),
                       toppra.constraint.JointAccelerationConstraint(np.stack([-a, a], 1))]
        instance = toppra.algorithm.TOPPRA(constraints, path, gridpoints=np.linspace(0.0, 1.0, TOPPRA_GRIDPOINTS),
                                           parametrizer="ParametrizeConstAccel")
        trajectory = instance.compute_trajectory(0, 0)
        duration = float(trajectory.duration) if trajectory is not None else math.nan
    except Exception:  # toppra raises assorted errors on degenerate paths; the caller counts them
        return math.nan
    return duration if math.isfinite(duration) and duration > 0 else math.nan


def duration_ratio(duration: float, q: np.ndarray, limits: DynamicLimits) -> float:
    """duration / toppra's time-optimal duration of the same path (nan where toppra fails)."""
    optimal = toppra_duration(q, limits)
    return float(duration) / optimal if math.isfinite(optimal) else math.nan


def jerk_of(t: np.ndarray, q: np.ndarray, qddd: np.ndarray | None) -> float:
    """Normalised jerk of one trajectory; nan where no jerk came with it (old servers)."""
    if qddd is None:
        return math.nan
    qddd = np.asarray(qddd, dtype=float)
    if qddd.shape != np.shape(q):
        return math.nan
    return float(normalised_jerk(np.asarray(t, dtype=float), np.asarray(q, dtype=float), qddd)[0])


def _median(values: list[float]) -> float:
    a = np.asarray(values, dtype=float)
    a = a[~np.isnan(a)]
    return float(np.median(a)) if a.size else math.nan


@dataclass
class MotionStats:
    """Per row: the duration, duration ratio and normalised jerk of each valid best trajectory."""

    limits: DynamicLimits
    durations: list[float] = field(default_factory=list)
    ratios: list[float] = field(default_factory=list)
    jerks: list[float] = field(default_factory=list)
    toppra_failed: int = 0

    def add(self, t: np.ndarray, q: np.ndarray, qddd: np.ndarray | None) -> None:
        t = np.asarray(t, dtype=float)
        duration = float(t[-1] - t[0])
        ratio = duration_ratio(duration, q, self.limits)
        self.toppra_failed += int(math.isnan(ratio))
        self.durations.append(duration)
        self.ratios.append(ratio)
        self.jerks.append(jerk_of(t, q, qddd))

    def fields(self) -> dict[str, float]:
        """The Row fields: medians (nan where no query gave a valid best trajectory)."""
        return {"duration_s": _median(self.durations), "duration_ratio": _median(self.ratios),
                "normalised_jerk": _median(self.jerks)}

    def note(self, note: str = "") -> str:
        """`note`, with the count of paths toppra failed on (left out of the ratio)."""
        if not self.toppra_failed:
            return note
        failed = f"toppra failed on {self.toppra_failed} of {len(self.ratios)} paths (ratio over the rest)"
        return f"{note}; {failed}" if note else failed


def smooth_timed(path: np.ndarray, limits: DynamicLimits, n_via: int = 12, length: int = 1024):
    """Rest-to-rest quintic through the simplified path resampled by arc length, timed with
    the same rule as ours (the smoothing an engineer would put after OMPL) -> t, q, qdd and
    the jerk S'''/T^3 (L, d) of the timed curve, S''' the phase gradient of S''."""
    via = resample_path(path, n_via + 2)
    d0, d1, d2 = via_point_operators(n_via, length)
    ev = lambda m: torch.as_tensor(m @ via)[None]
    s, s1, s2 = ev(d0), ev(d1), ev(d2)
    s3 = torch.as_tensor(np.gradient(s2[0].numpy(), 1.0 / (length - 1), axis=0))[None]
    as_t = lambda v: torch.as_tensor(v, dtype=torch.float64)
    T = float(minimum_duration(s1, s2, s3, as_t(limits.velocity), as_t(limits.acceleration), as_t(limits.jerk),
                               margin=1.01)[0])
    t = np.linspace(0, T, length)
    return t, s[0].numpy(), s2[0].numpy() / T**2, s3[0].numpy() / T**3
