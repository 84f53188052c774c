"""Guided sampling (ARCHITECTURE.md §4): ODE solvers over a field callable, the posterior field that
adds cost guidance to the learned prior, and endpoint inpainting.

The solvers know only `field(x, t) -> dx/dt`; guidance wraps the prior field into the
posterior field. t = 0 is noise, t = 1 a trajectory. The whole batch is one tensor.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from .field.checkpoint import LoadedModel
from .field.path import PATHS, LinearPath, ProbabilityPath, get_path
from .requests import Channels, GuidanceWeights, Solver
from .scenes import ObstacleTensors
from .splines import smoothing_operators

if TYPE_CHECKING:  # models.budget imports this module
    from .budget import Deadline

Field = Callable[[torch.Tensor, float], torch.Tensor]
Projection = Callable[[torch.Tensor, float], torch.Tensor]

EVALUATIONS_PER_STEP = {Solver.EULER: 1, Solver.MIDPOINT: 2, Solver.RK4: 4}


@dataclass(frozen=True)
class FlowTrace:
    """The end of an integration, and (when asked for) the state after every step.

    final (B, C, H) at t = 1; times (steps + 1,) and states, one (B, C, H) tensor per time
    starting with the initial state at t = 0, or both empty."""

    final: torch.Tensor
    times: tuple[float, ...] = ()
    states: tuple[torch.Tensor, ...] = ()


def integrate(field: Field, x0: torch.Tensor, steps: int, solver: Solver,
              project: Projection | None = None, keep_states: bool = False, t_start: float = 0.0,
              deadline: Deadline | None = None) -> FlowTrace:
    """Integrate dx/dt = field(x, t) from t = t_start (default 0) to 1 in `steps` equal steps.

    `project(x, t)` runs after every step (endpoint inpainting); `keep_states` keeps the
    (projected) state after every step, for the figures of the flow. `deadline` is checked
    before every evaluation of the field (models.budget: PlanInterrupted once it passes or is
    cancelled): one RK4 step of 256 trajectories took 7 s on a loaded 2-core CPU."""
    if deadline is not None:
        field = _checked(field, deadline)
    dt = (1.0 - t_start) / steps
    x = x0
    times, states = ([t_start], [x0]) if keep_states else ([], [])
    for i in range(steps):
        t = t_start + i * dt
        if solver is Solver.EULER:
            x = x + dt * field(x, t)
        elif solver is Solver.MIDPOINT:
            k1 = field(x, t)
            x = x + dt * field(x + 0.5 * dt * k1, t + 0.5 * dt)
        elif solver is Solver.RK4:
            k1 = field(x, t)
            k2 = field(x + 0.5 * dt * k1, t + 0.5 * dt)
            k3 = field(x + 0.5 * dt * k2, t + 0.5 * dt)
            k4 = field(x + dt * k3, t + dt)
            x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        else:  # pragma: no cover - Solver is an enum
            raise ValueError(f"unknown solver {solver}")
        if project is not None:
            x = project(x, t + dt)
        if keep_states:
            times.append(t + dt)
            states.append(x)
    return FlowTrace(x, tuple(times), tuple(states))


def _checked(field: Field, deadline: Deadline) -> Field:
    def checked(x: torch.Tensor, t: float) -> torch.Tensor:
        deadline.check()
        return field(x, t)
    return checked


@dataclass(frozen=True)
class Condition:
    """Normalised start and goal (d,) each, and the network's condition tensor (B, 2d)."""

    start: torch.Tensor
    goal: torch.Tensor
    batch: int

    @property
    def tensor(self) -> torch.Tensor:
        return torch.cat([self.start, self.goal]).expand(self.batch, -1)


def inpaint_endpoints(x0: torch.Tensor, condition: Condition, path: ProbabilityPath | None = None) -> Projection:
    """Projection setting waypoint 0 and H-1 of every state channel to their values on the
    path at time t for the endpoint data (start | goal, Q' = Q'' = 0); `x0` is the noise
    (B, 3d, H). Linear path: positions (1 - t) e + t (start | goal), Q' and Q'' (1 - t) e."""
    path = path or LinearPath()
    d = condition.start.shape[0]
    noise_ends = x0[:, :3 * d][:, :, [0, -1]]
    data_ends = torch.zeros_like(noise_ends)
    data_ends[:, :d, 0] = condition.start
    data_ends[:, :d, 1] = condition.goal

    def project(x: torch.Tensor, t: float) -> torch.Tensor:
        x = x.clone()
        tt = torch.full((x.shape[0],), t, dtype=x.dtype, device=x.device)
        x[:, :, [0, -1]] = path.interpolant(noise_ends, data_ends, tt)
        return x

    return project


class PosteriorField:
    """F(X, t) = prior * f_theta(X, t, c) - sum_j lambda_j grad C_j(X1_hat),
    X1_hat = X + (1 - t) f_theta: costs are evaluated on the one-step estimate of the end
    point and the gradient is applied to X (no back-propagation through the network).

    For a higher-order path F is the derivative of the whole state (the path's flow-time ODE)
    and the gradient is applied to the derivative of [Q, Q', Q''], so lambda keeps its meaning
    (a speed in normalised units per unit of flow time)."""

    def __init__(self, model: LoadedModel, condition: Condition, obstacles: ObstacleTensors,
                 collision_radius: float, weights: GuidanceWeights):
        self.model = model
        # a diffusion checkpoint ("ddpm") only borrows the cost gradients: no flow path
        self.path = get_path(model.path) if model.path in PATHS else LinearPath()
        self.cond = condition.tensor
        self.obstacles = obstacles
        self.radius = collision_radius
        self.weights = weights
        self.evaluations = 0
        horizon = model.horizon
        dtype = torch.float32
        ops = smoothing_operators(horizon, 16)
        self._smooth = [torch.as_tensor(o, dtype=dtype, device=model.device) for o in ops]
        self._guided = obstacles.count > 0 and weights.collision > 0 or weights.smoothness > 0 or weights.consistency > 0

    def prior(self, x: torch.Tensor, t: float) -> torch.Tensor:
        self.evaluations += 1
        tt = torch.full((x.shape[0],), t, dtype=x.dtype, device=x.device)
        with torch.inference_mode():
            return self.model.network(x, tt, self.cond)

    def __call__(self, x: torch.Tensor, t: float) -> torch.Tensor:
        f = self.prior(x, t)
        w = self.weights
        out = w.prior * self.path.state_derivative(x, f)
        if self._guided and t >= w.start_fraction - 1e-9:
            grad = self.cost_gradient(self.path.endpoint_estimate(x, f, t))
            if self.path.order == 1:
                out = out - grad
            else:
                out = torch.cat([out[:, :grad.shape[1]] - grad, out[:, grad.shape[1]:]], dim=1)
        return out

    def cost_gradient(self, x1: torch.Tensor) -> torch.Tensor:
        """Weighted cost gradient (B, 3d, H) in normalised state units."""
        w = self.weights
        norm = self.model.normalisation
        d = x1.shape[1] // 3
        grad = torch.zeros_like(x1)
        if w.collision > 0 and self.obstacles.count:
            # d/dQn of sum relu(margin - clearance(Q)): minus the signed distance's direction
            # where the hinge is active, times dQ/dQn (half the limits' span per axis)
            q = norm.decode(x1)[0]  # (B, H, d)
            # the obstacles' own distance: ObstacleTensors for a point robot, the Panda's sphere
            # clearance over joint configurations (models.worlds.guidance_field)
            sdf, direction = self.obstacles.distance_with_gradient(q)
            active = (w.margin - (sdf - self.radius)) > 0
            half = 0.5 * torch.as_tensor(norm.upper - norm.lower, dtype=x1.dtype, device=x1.device)
            g = -direction * active[..., None].to(x1.dtype) * half
            # Unit-length direction per waypoint (clipped), then one smooth field for Q, Q', Q''.
            g = g / g.norm(dim=-1, keepdim=True).clamp(min=1e-12) * g.norm(dim=-1, keepdim=True).clamp(max=w.clip)
            g = g.nan_to_num(0.0)
            s0, s1, s2 = self._smooth
            vs = torch.as_tensor(norm.velocity_scale, dtype=x1.dtype, device=x1.device)
            acs = torch.as_tensor(norm.acceleration_scale, dtype=x1.dtype, device=x1.device)
            gq = torch.einsum("hk,bkd->bhd", s0, g)
            gv = torch.einsum("hk,bkd->bhd", s1, g) / vs
            ga = torch.einsum("hk,bkd->bhd", s2, g) / acs
            grad += w.collision * torch.cat([gq, gv, ga], dim=-1).transpose(1, 2)
        if w.smoothness > 0:
            grad[:, 2 * d:] += w.smoothness * x1[:, 2 * d:]
        if w.consistency > 0:
            # Q' against the finite difference of Q (both in normalised units).
            h = x1.shape[-1]
            vs = torch.as_tensor(norm.velocity_scale, dtype=x1.dtype, device=x1.device)[None, :, None]
            fd = torch.gradient(x1[:, :d], spacing=1.0 / (h - 1), dim=-1)[0] / vs
            grad[:, d:2 * d] += w.consistency * (x1[:, d:2 * d] - fd)
        return grad


@dataclass(frozen=True)
class FlowSample:
    """What the sampling stage hands on: the channels in physical phase units (float64, CPU),
    the number of network evaluations, and the positions (B, H, d) after every step when
    asked for (`positions_by_time`, t = 0 first)."""

    channels: Channels
    evaluations: int
    positions_by_time: tuple[tuple[float, np.ndarray], ...] = ()


def sample_flow(model: LoadedModel, start: np.ndarray, goal: np.ndarray, batch: int, obstacles: ObstacleTensors,
                collision_radius: float, weights: GuidanceWeights, steps: int, solver: Solver,
                generator: torch.Generator | None = None, keep_states: bool = False,
                refine: Channels | None = None, t_start: float = 0.0,
                deadline: Deadline | None = None) -> FlowSample:
    """The one FlowMP sampling path (service, benchmark, paper tables, figures): `batch`
    trajectories from start to goal (physical units) through the posterior field, integrated
    from noise with `solver` in `steps` steps. `obstacles` live on the model's device.

    `refine` (channels of `batch` trajectories, e.g. the fallback planner's paths) starts the
    flow at time `t_start` from the path's interpolant between fresh noise and those channels
    instead of from pure noise at t = 0: the field then redraws them as it would its own
    samples, keeping their route (the larger t_start, the closer). `deadline` is checked before
    every evaluation of the field."""
    norm = model.normalisation
    as_t = lambda v: torch.as_tensor(np.asarray(v, dtype=float), dtype=torch.float32, device=model.device)
    condition = Condition(norm.normalise_positions(as_t(start)), norm.normalise_positions(as_t(goal)), batch)
    d = condition.start.shape[0]
    noise = torch.randn((batch, 3 * d, model.horizon), generator=generator, dtype=torch.float32).to(model.device)
    field = PosteriorField(model, condition, obstacles, collision_radius, weights)
    project = inpaint_endpoints(noise, condition, field.path)
    if refine is None:
        t_start = 0.0
        x0 = field.path.initial_state(noise)
    else:
        data = norm.encode(*(torch.as_tensor(c, dtype=torch.float32, device=model.device)
                             for c in (refine.q, refine.qd, refine.qdd)))
        x0 = field.path.interpolant(noise, data, torch.full((batch,), float(t_start), device=model.device))
    trace = integrate(field, project(x0, t_start), steps, solver, project, keep_states, t_start, deadline)
    q, qd, qdd = norm.decode(trace.final[:, :3 * d])
    positions = tuple((t, norm.decode(x[:, :3 * d])[0].double().cpu().numpy())
                      for t, x in zip(trace.times, trace.states))
    return FlowSample(Channels(q.double().cpu(), qd.double().cpu(), qdd.double().cpu()), field.evaluations, positions)
