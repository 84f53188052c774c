"""Quintic B-splines: the final-trajectory fit (ARCHITECTURE.md §1), the expert via-point spline
(ARCHITECTURE.md §2) and time scaling within velocity/acceleration/jerk limits (ARCHITECTURE.md §5).

Both splines are linear in their data for fixed knots, so each is built once as a constant
matrix and applied to a whole batch with one matrix product.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch
from scipy.interpolate import BSpline, make_interp_spline

DEGREE = 5


def clamped_knots(n_ctrl: int, degree: int = DEGREE) -> np.ndarray:
    """Clamped uniform knot vector on [0, 1] for `n_ctrl` control points."""
    interior = np.linspace(0.0, 1.0, n_ctrl - degree + 1)[1:-1]
    return np.concatenate([np.zeros(degree + 1), interior, np.ones(degree + 1)])


@lru_cache(maxsize=64)
def _basis(knots: tuple[float, ...], length: int, order: int) -> np.ndarray:
    """Basis matrix (length, n_ctrl) of the `order`-th phase derivative at s = linspace(0, 1, length)."""
    return _basis_values(knots, length, order)


def _basis_values(knots: tuple[float, ...], length: int, order: int) -> np.ndarray:
    return _phase_basis(knots, np.linspace(0.0, 1.0, length), order)


def _phase_basis(knots: tuple[float, ...], s: np.ndarray, order: int) -> np.ndarray:
    """Basis matrix (len(s), n_ctrl) of the `order`-th phase derivative at phases s in [0, 1]."""
    knots_arr = np.asarray(knots)
    n_ctrl = len(knots_arr) - DEGREE - 1
    spline = BSpline(knots_arr, np.eye(n_ctrl), DEGREE, extrapolate=False)
    if order:
        spline = spline.derivative(order)
    end = s >= 1.0
    # extrapolate=False gives nan exactly at s=1 for some scipy versions: evaluate just inside
    values = spline(np.where(end, np.nextafter(1.0, 0.0), s))
    if order == 0:
        # clamped knots: S(0) and S(1) are exactly the first and last control points
        values[s <= 0.0], values[end] = np.eye(n_ctrl)[0], np.eye(n_ctrl)[-1]
    return values


def basis_matrix(knots: tuple[float, ...], length: int, order: int) -> np.ndarray:
    """The (length, n_ctrl) basis of the `order`-th phase derivative (cached, read-only use)."""
    return _basis(tuple(knots), length, order)


@dataclass(frozen=True)
class QuinticFit:
    """Constrained weighted least-squares quintic fit to the three sampled channels.

    Minimises |S - Q|^2 + a |S' - Q'|^2 + b |S'' - Q''|^2 over the control points, with
    S, S', S'' at s = 0 and s = 1 equal to the channels' endpoint values. The solution is
    `control = operator @ [Q; Q'; Q'']`, one (n_ctrl, 3H) matrix for all samples and axes.
    """

    horizon: int
    n_ctrl: int
    weight_velocity: float
    weight_acceleration: float
    knots: tuple[float, ...] = field(repr=False)
    operator: np.ndarray = field(repr=False)

    @staticmethod
    def build(horizon: int = 64, n_ctrl: int = 32, weight_velocity: float = 1e-2,
              weight_acceleration: float = 1e-4) -> "QuinticFit":
        if n_ctrl < 2 * 3 + 1 or n_ctrl > horizon:
            raise ValueError(f"n_ctrl must be in [7, horizon], got {n_ctrl}")
        knots = tuple(clamped_knots(n_ctrl))
        b0, b1, b2 = (_basis(knots, horizon, k) for k in range(3))
        design = np.vstack([b0, np.sqrt(weight_velocity) * b1, np.sqrt(weight_acceleration) * b2])
        data_weights = np.concatenate([np.ones(horizon), np.full(horizon, np.sqrt(weight_velocity)),
                                       np.full(horizon, np.sqrt(weight_acceleration))])
        # Equality constraints: S, S', S'' at both ends equal the channels' end samples.
        constraints = np.vstack([b0[0], b1[0], b2[0], b0[-1], b1[-1], b2[-1]])
        select = np.zeros((6, 3 * horizon))
        for row, (channel, k) in enumerate([(0, 0), (1, 0), (2, 0), (0, -1), (1, -1), (2, -1)]):
            select[row, channel * horizon + (k % horizon)] = 1.0
        # KKT system [[2 A^T A, C^T], [C, 0]] [c; mu] = [2 A^T W y; E y]
        kkt = np.block([[2 * design.T @ design, constraints.T], [constraints, np.zeros((6, 6))]])
        rhs = np.vstack([2 * design.T * data_weights, select])
        solution = np.linalg.solve(kkt, rhs)
        return QuinticFit(horizon, n_ctrl, weight_velocity, weight_acceleration, knots, solution[:n_ctrl])

    def fit(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Control points (N, n_ctrl, d) from channels (N, H, d) in physical phase units."""
        stacked = torch.cat([q, qd, qdd], dim=1)  # (N, 3H, d)
        op = torch.as_tensor(self.operator, dtype=q.dtype, device=q.device)
        return torch.einsum("ch,nhd->ncd", op, stacked)

    def basis(self, length: int, order: int, like: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(_basis(self.knots, length, order), dtype=like.dtype, device=like.device)

    def evaluate(self, control: torch.Tensor, length: int, orders: tuple[int, ...] = (0, 1, 2)) -> list[torch.Tensor]:
        """S^(k) at `length` evenly spaced phases for each k in `orders`; each (N, length, d)."""
        return [torch.einsum("lc,ncd->nld", self.basis(length, k, control), control) for k in orders]

    def evaluate_steps(self, control: torch.Tensor, steps: np.ndarray,
                       orders: tuple[int, ...] = (0, 1, 2)) -> list[torch.Tensor]:
        """S^(k) at phases j / steps[i], j = 0 .. steps[i], for each trajectory i, padded at rest
        to max(steps) + 1 points (S(1) and zero derivatives): a fixed-rate evaluation of a batch
        whose durations differ. Each (N, max(steps) + 1, d); rows sharing a step count share
        their basis (the same as `evaluate` at steps + 1 points)."""
        steps = np.asarray(steps, dtype=np.int64)
        n, points = control.shape[0], int(steps.max()) + 1
        counts = np.unique(steps).tolist()
        phases = np.concatenate([np.linspace(0.0, 1.0, m + 1) for m in counts])  # every count's grid, one call
        starts = np.cumsum([0] + [m + 1 for m in counts])
        out = [control.new_zeros((n, points, control.shape[2])) for _ in orders]
        for value, k in zip(out, orders):
            basis = torch.as_tensor(_phase_basis(self.knots, phases, k), dtype=control.dtype, device=control.device)
            for m, start in zip(counts, starts.tolist()):
                rows = torch.as_tensor(np.flatnonzero(steps == m))
                value[rows, :m + 1] = torch.einsum("lc,ncd->nld", basis[start:start + m + 1], control[rows])
                if k == 0:
                    value[rows, m + 1:] = control[rows, -1:]  # at rest at the goal after the motion
        return out

    def derivative_bounds(self, control: torch.Tensor, orders: tuple[int, ...] = (1, 2, 3)) -> list[torch.Tensor]:
        """Upper bounds (N, d) of max over s in [0, 1] of |S^(k)(s)| per axis, for each k.

        Sound, not sampled: S^(k) is a B-spline of degree 5 - k whose values lie in the convex
        hull of its control points; after refining its knots BOUND_REFINE-fold those control
        points are within ~1% of the curve's peaks (median 0.01%, tests/test_splines.py). The
        cost does not depend on how densely the trajectory is later sampled.
        """
        out = []
        for k in orders:
            op = torch.as_tensor(refined_derivative_operator(self.n_ctrl, k), dtype=control.dtype, device=control.device)
            out.append(torch.einsum("rc,ncd->nrd", op, control).abs().amax(dim=1))
        return out


BOUND_REFINE = 16


@lru_cache(maxsize=16)
def refined_derivative_operator(n_ctrl: int, order: int, refine: int = BOUND_REFINE) -> np.ndarray:
    """(R, n_ctrl) matrix: control points of S^(order) on a knot vector with every interval
    split into `refine` equal parts (exact knot insertion: the refined spline is the same
    curve, solved for at the refined Greville abscissae)."""
    derivative = BSpline(clamped_knots(n_ctrl), np.eye(n_ctrl), DEGREE).derivative(order)
    k, t = derivative.k, derivative.t
    breaks = np.unique(t)
    fine = np.concatenate([np.linspace(a, b, refine + 1)[:-1] for a, b in zip(breaks[:-1], breaks[1:])] + [breaks[-1:]])
    t_fine = np.concatenate([np.zeros(k), fine, np.ones(k)])
    n_fine = len(t_fine) - k - 1
    if k == 0:
        greville = 0.5 * (t_fine[:-1] + t_fine[1:])
    else:
        greville = np.array([t_fine[i + 1:i + k + 1].mean() for i in range(n_fine)])
    collocation = BSpline(t_fine, np.eye(n_fine), k)(greville)
    return np.linalg.solve(collocation, derivative(greville))


@lru_cache(maxsize=16)
def smoothing_operators(horizon: int, n_ctrl: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares projection (H, H) of a per-waypoint signal on a quintic spline with
    `n_ctrl` clamped uniform control points, and that spline's first and second phase
    derivatives: S0 @ y, S1 @ y, S2 @ y are one smooth curve and its derivatives."""
    knots = tuple(clamped_knots(n_ctrl))
    b0, b1, b2 = (_basis(knots, horizon, k) for k in range(3))
    pinv = np.linalg.pinv(b0)
    return b0 @ pinv, b1 @ pinv, b2 @ pinv


@lru_cache(maxsize=16)
def rest_to_rest_projection(horizon: int, n_ctrl: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pieces of a least-squares fit of a rest-to-rest quintic to H samples.

    With the first three control points at the start and the last three at the goal, a
    clamped quintic starts and ends there at rest. Returns the basis (3, H, n) of S, S', S'';
    the pseudo-inverse (n - 6, H) of the free columns; and the pinned columns' sums (H,)
    for the start and for the goal."""
    knots = tuple(clamped_knots(n_ctrl))
    basis = np.stack([_basis(knots, horizon, k) for k in range(3)])
    b0 = basis[0]
    return basis, np.linalg.pinv(b0[:, 3:-3]), b0[:, :3].sum(axis=1), b0[:, -3:].sum(axis=1)


# ---------------------------------------------------------------------------------------
# Expert via-point splines
# ---------------------------------------------------------------------------------------

@lru_cache(maxsize=16)
def via_point_operators(n_via: int, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matrices (length, n_via + 2) mapping [start, via_1..via_n, goal] to the interpolating
    rest-to-rest quintic spline's S, S', S'' at `length` evenly spaced phases."""
    nodes = np.linspace(0.0, 1.0, n_via + 2)
    rest = [(1, np.zeros(n_via + 2)), (2, np.zeros(n_via + 2))]
    spline = make_interp_spline(nodes, np.eye(n_via + 2), k=DEGREE, bc_type=(rest, rest))
    s = np.linspace(0.0, 1.0, length)
    return spline(s), spline.derivative(1)(s), spline.derivative(2)(s)


# ---------------------------------------------------------------------------------------
# Time scaling
# ---------------------------------------------------------------------------------------

# A duration within this (relative) of a whole number of dt steps counts as that number
STEP_ROUNDING = 1e-12


def fixed_rate_steps(duration: torch.Tensor, dt: float) -> torch.Tensor:
    """Whole numbers of dt steps (N,) covering each duration (N,): the duration rounded up to
    a multiple of dt. Uniformly slower, the trajectory stays within the limits it was timed in."""
    return torch.ceil(duration / dt * (1.0 - STEP_ROUNDING)).clamp(min=1)


def minimum_duration(d1: torch.Tensor, d2: torch.Tensor, d3: torch.Tensor, max_velocity: torch.Tensor,
                     max_acceleration: torch.Tensor, max_jerk: torch.Tensor,
                     margin: float = 1.0, floor: float = 1e-3) -> torch.Tensor:
    """Shortest duration T (N,) with |S'|/T <= v, |S''|/T^2 <= a, |S'''|/T^3 <= j per axis.

    d1, d2, d3: phase derivatives (N, L, d) on a dense grid; limits (d,). `margin` >= 1
    covers the peaks between grid points.
    """
    t_vel = (d1.abs() / max_velocity).amax(dim=(1, 2))
    t_acc = (d2.abs() / max_acceleration).amax(dim=(1, 2)).sqrt()
    t_jerk = (d3.abs() / max_jerk).amax(dim=(1, 2)).pow(1.0 / 3.0)
    return (torch.stack([t_vel, t_acc, t_jerk]).amax(dim=0) * margin).clamp(min=floor)
