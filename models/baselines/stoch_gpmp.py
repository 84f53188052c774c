"""Stoch-GPMP (Urain et al., "Learning implicit priors for motion optimization", IROS 2022;
the stochastic GPMP baseline of the MPD paper's comparisons, after anindex/stoch_gpmp).

A trajectory is H support states z_k = [q_k, q'_k] (position and phase velocity: the duration
is taken as 1, so s_k = k / (H - 1) is time and dt = 1 / (H - 1)). Its prior is the
constant-velocity Gaussian process (white-noise acceleration with power spectral density
sigma_gp^2 I per axis),

    z_{k+1} = Phi z_k + w_k,   Phi = [[I, dt I], [0, I]],
    Q^{-1}  = sigma_gp^-2 [[12/dt^3, -6/dt^2], [-6/dt^2, 4/dt]]  (per axis),

joined by a start factor N([start, 0], sigma_start^2 I) on z_0 and a goal factor
N([goal, 0], sigma_goal^2 I) on z_{H-1}: one Gaussian over the whole trajectory with
precision P = A^T W A (A stacks the factors' Jacobians, W their inverse covariances). The axes
are independent and share P, so P is (2H, 2H), built once per (H, sigmas).

The optimiser keeps `batch` independent particle means (MPD's num_particles_per_goal, one
goal): each starts as a draw from the prior with sigma_gp_init, so the means begin in
different places and may end in different homotopy classes. Every iteration draws
`num_samples` perturbations per mean from the zero-mean prior with sigma_gp_sample (their
covariance P^-1 is tiny at both ends, so the endpoints stay put), scores each sample by

    cost = GP prior cost (sum_k e_k^T Q^{-1} e_k with sigma_gp, e_k = z_{k+1} - Phi z_k)
         + collision_weight * sum_k relu(margin - (sdf(q_k) - radius))
         + collision_weight * sum_k |q_k outside the robot's position limits|_1

(the analytic signed distance of models.scenes, through models.polish.collision_hinge), and
moves the mean by step_size x the softmax(-cost / temperature)-weighted average
perturbation (MPPI). The upstream code adds an importance-sampling cross term
temperature * v^T P u to the cost and writes the collision cost as a squared hinge over
sigma_coll^2 and has no limit term; here the collision term is the linear hinge the rest of
this project uses (the same weight holds positions inside the limits, which verification
demands) and the cross term is left out. temperature and collision_weight were chosen on
dense2d (six queries, 100 iterations, success after the shared polish); they are not the
upstream numbers, whose units differ. Everything is one tensor over (batch, samples, axes,
waypoints); only the iterations loop in Python.

Output channels (physical phase units): Q = the means' positions, Q' = their velocities,
Q'' = the finite difference of Q' along the waypoints (spacing 1 / (H - 1)); the endpoint
states are set exactly (Q = start / goal, Q' = Q'' = 0).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from ..requests import Channels
from ..polish import collision_hinge
from ..scenes import ObstacleTensors
from .interface import BaselineQuery, TrajectorySampler, rest_to_rest

__all__ = ["StochGPMP", "GPPrior", "gp_prior", "gp_cost"]


@dataclass(frozen=True)
class GPPrior:
    """The start/goal-conditioned constant-velocity GP over one axis, states ordered
    [q_0, v_0, q_1, v_1, ...] (2H,).

    mean_start, mean_goal: (2H,) so that the prior mean of an axis is
        mean_start * start_axis + mean_goal * goal_axis (both end velocities zero);
    covariance_factor: (2H, 2H) lower Cholesky factor C of P^{-1} (a draw is mean + C eps).
    """

    horizon: int
    mean_start: np.ndarray
    mean_goal: np.ndarray
    covariance_factor: np.ndarray

    def mean(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Prior mean (d, 2H) for start, goal (d,)."""
        return np.outer(start, self.mean_start) + np.outer(goal, self.mean_goal)


def _transition_precision(dt: float, sigma: float) -> np.ndarray:
    return np.array([[12.0 / dt**3, -6.0 / dt**2], [-6.0 / dt**2, 4.0 / dt]]) / sigma**2


@lru_cache(maxsize=16)
def gp_prior(horizon: int, sigma_gp: float, sigma_start: float, sigma_goal: float) -> GPPrior:
    """Build P = A^T W A for one axis (float64), its mean operators and the Cholesky factor of P^{-1}."""
    n = 2 * horizon
    dt = 1.0 / (horizon - 1)
    phi = np.array([[1.0, dt], [0.0, 1.0]])
    # Factor rows: start (2), transitions e_k = z_{k+1} - Phi z_k (2 (H - 1)), goal (2).
    transitions = np.kron(np.eye(horizon - 1, horizon, k=1), np.eye(2)) - np.kron(np.eye(horizon - 1, horizon), phi)
    A = np.vstack([np.eye(2, n), transitions, np.eye(2, n, k=n - 2)])
    W = np.zeros((n + 2, n + 2))
    W[:2, :2] = np.eye(2) / sigma_start**2
    W[2:-2, 2:-2] = np.kron(np.eye(horizon - 1), _transition_precision(dt, sigma_gp))
    W[-2:, -2:] = np.eye(2) / sigma_goal**2
    precision = A.T @ W @ A
    gain = np.linalg.solve(precision, A.T @ W)  # mean = gain @ b, b = [start, 0, 0 ..., goal, 0]
    covariance = np.linalg.inv(precision)
    covariance = 0.5 * (covariance + covariance.T)
    factor = np.linalg.cholesky(covariance)
    return GPPrior(horizon, gain[:, 0].copy(), gain[:, -2].copy(), factor)


def gp_cost(q: torch.Tensor, v: torch.Tensor, sigma_gp: float) -> torch.Tensor:
    """sum_k e_k^T Q^{-1} e_k over the transitions and axes: q, v (..., H, d) -> (...)."""
    h = q.shape[-2]
    dt = 1.0 / (h - 1)
    e_q = q[..., 1:, :] - q[..., :-1, :] - dt * v[..., :-1, :]
    e_v = v[..., 1:, :] - v[..., :-1, :]
    m = _transition_precision(dt, sigma_gp)
    return (m[0, 0] * e_q.square() + 2.0 * m[0, 1] * e_q * e_v + m[1, 1] * e_v.square()).sum(dim=(-2, -1))


@dataclass(frozen=True)
class StochGPMP(TrajectorySampler):
    """Stoch-GPMP with `batch` independent particle means (see the module docstring).

    Sigmas are in the phase units of a unit-duration trajectory (positions in metres or
    radians, velocities per unit phase). sigma_gp = 0.1 is the paper's 2-D prior cost; the
    init and sample sigmas set how far the initial means spread and how far one iteration
    looks (the prior's standard deviation at mid-trajectory is about 0.072 sigma)."""

    name: str = "stoch_gpmp"
    iterations: int = 700
    num_samples: int = 64
    step_size: float = 1.0
    temperature: float = 1e3
    sigma_gp: float = 0.1
    sigma_gp_init: float = 2.0
    sigma_gp_sample: float = 0.5
    sigma_start: float = 1e-4
    sigma_goal: float = 1e-4
    collision_weight: float = 1e4
    margin: float = 0.02

    def sample(self, query: BaselineQuery) -> Channels:
        robot = query.robot
        d, h, batch, s = robot.dof, query.horizon, query.batch, self.num_samples
        dtype = torch.float32
        generator = torch.Generator().manual_seed(query.seed)
        start, goal = np.asarray(query.start, dtype=float), np.asarray(query.goal, dtype=float)
        obstacles = ObstacleTensors.from_obstacles(query.obstacles, d, dtype=dtype)
        lower = torch.as_tensor(robot.lower, dtype=dtype)
        upper = torch.as_tensor(robot.upper, dtype=dtype)

        init = gp_prior(h, self.sigma_gp_init, self.sigma_start, self.sigma_goal)
        sampling = gp_prior(h, self.sigma_gp_sample, self.sigma_start, self.sigma_goal)
        prior_mean = torch.as_tensor(init.mean(start, goal), dtype=dtype)  # (d, 2H)
        c_init = torch.as_tensor(init.covariance_factor, dtype=dtype)
        c_sample_t = torch.as_tensor(sampling.covariance_factor.T.copy(), dtype=dtype)

        def draws(shape: tuple[int, ...], factor_t: torch.Tensor) -> torch.Tensor:
            return torch.randn(*shape, d, 2 * h, generator=generator, dtype=dtype) @ factor_t

        def split(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """(..., d, 2H) states -> positions, velocities (..., H, d), contiguous: on the
            strided views the signed distance takes ~5x as long."""
            return z[..., 0::2].transpose(-1, -2).contiguous(), z[..., 1::2].transpose(-1, -2).contiguous()

        means = prior_mean + draws((batch,), c_init.T.contiguous())  # (B, d, 2H)
        for _ in range(self.iterations):
            perturbation = draws((batch, s), c_sample_t)  # (B, S, d, 2H)
            q, v = split(means[:, None] + perturbation)
            cost = gp_cost(q, v, self.sigma_gp)
            if obstacles.count:
                hinge = collision_hinge(q.view(batch * s, h, d), obstacles, robot.collision_radius, self.margin)
                cost = cost + self.collision_weight * hinge.reshape(batch, s)
            outside = (torch.relu(q - upper) + torch.relu(lower - q)).sum(dim=(-2, -1))
            cost = cost + self.collision_weight * outside
            weights = torch.softmax(-cost / self.temperature, dim=1)  # (B, S)
            means = means + self.step_size * torch.einsum("bs,bsdn->bdn", weights, perturbation)

        q, qd = split(means)
        q, qd = q.double(), qd.double()
        qdd = torch.gradient(qd, spacing=1.0 / (h - 1), dim=1)[0]
        return rest_to_rest(Channels(q, qd, qdd), start, goal)
