"""Guided sampling (ARCHITECTURE.md §4): ODE solvers over a field callable, the posterior field that
adds cost guidance to the learned prior, and endpoint inpainting.

The solvers know only `field(x, t) -> dx/dt`; guidance wraps the prior field into the
posterior field. t = 0 is noise, t = 1 a trajectory. The whole batch is one tensor.

`sample_flow_batch` integrates several tasks (one request's start, goal, obstacles, guidance
and noise generator each) in lockstep: one network evaluation over all their rows per solver
stage, each task's guidance and inpainting on its own rows. `sample_flow` is the one-task case
of the same code, so a seeded task gets the same samples alone or merged (ARCHITECTURE.md §4).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol, Sequence

import numpy as np
import torch

from .field.checkpoint import INFERENCE_ROWS, LoadedModel
from .field.path import PATHS, LinearPath, ProbabilityPath, get_path
from .requests import Channels, GuidanceWeights, Solver
from .scenes import ObstacleTensors
from .splines import smoothing_operators

if TYPE_CHECKING:  # models.budget imports this module
    from .budget import Deadline

Field = Callable[[torch.Tensor, float], torch.Tensor]
Projection = Callable[[torch.Tensor, float], torch.Tensor]

# the flow times, in steps, at which one step of each solver evaluates the field (`integrate`)
_STAGE_TIMES = {Solver.EULER: (0.0,), Solver.MIDPOINT: (0.0, 0.5), Solver.RK4: (0.0, 0.5, 0.5, 1.0)}
EVALUATIONS_PER_STEP = {solver: len(times) for solver, times in _STAGE_TIMES.items()}


GUIDANCE_START = GuidanceWeights(collision=0.0).start_fraction  # the default flow time guidance starts at


def evaluation_times(solver: Solver, steps: int, t_start: float = 0.0) -> tuple[float, ...]:
    """The flow times at which `integrate` evaluates the field, in order."""
    dt = (1.0 - t_start) / steps
    return tuple(t_start + (i + s) * dt for i in range(steps) for s in _STAGE_TIMES[solver])


def guidance_start(solver: Solver, steps: int, start_fraction: float = GUIDANCE_START) -> float:
    """The flow time from which guidance acts at (solver, steps): `start_fraction`, or 0 when no
    evaluation of that setting reaches it (one Euler step evaluates at t = 0 only, where guidance
    from t = 0.25 never acts; from t = 0 it corrects the one-step end-point estimate)."""
    if max(evaluation_times(solver, steps)) < start_fraction - 1e-9:
        return 0.0
    return start_fraction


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
    """Normalised start and goal, each (d,) or one per row (B, d), and the network's condition
    tensor (B, 2d)."""

    start: torch.Tensor
    goal: torch.Tensor
    batch: int

    @property
    def tensor(self) -> torch.Tensor:
        goal = self.goal.expand(self.batch, -1)
        return torch.cat([self.start.expand(self.batch, -1), goal], dim=1)


def inpaint_endpoints(x0: torch.Tensor, condition: Condition, path: ProbabilityPath | None = None) -> Projection:
    """Projection setting waypoint 0 and H-1 of every state channel to their values on the
    path at time t for the endpoint data (start | goal, Q' = Q'' = 0); `x0` is the noise
    (B, 3d, H). Linear path: positions (1 - t) e + t (start | goal), Q' and Q'' (1 - t) e."""
    path = path or LinearPath()
    d = condition.start.shape[-1]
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
            return self.model.inference_network()(x, tt, self.cond)

    def __call__(self, x: torch.Tensor, t: float) -> torch.Tensor:
        return self.posterior(x, self.prior(x, t), t)

    def posterior(self, x: torch.Tensor, f: torch.Tensor, t: float) -> torch.Tensor:
        """F(X, t) from the prior's output f = f_theta(X, t, c) (evaluated by the caller,
        possibly over more rows than this field's, models.sampler.MergedField)."""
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


class FlowSampler(Protocol):
    """What the planner calls to sample: `sample_flow`, or a service's batcher with the same
    signature that merges concurrent calls (flowmp.service.batching). `goal` is (d,), or
    (batch, d) for a goal per row."""

    def __call__(self, model: LoadedModel, start: np.ndarray, goal: np.ndarray, batch: int,
                 obstacles: ObstacleTensors, collision_radius: float, weights: GuidanceWeights, steps: int,
                 solver: Solver, generator: torch.Generator | None = None, *,
                 deadline: Deadline | None = None) -> FlowSample: ...


@dataclass(frozen=True)
class SamplingTask:
    """One caller's share of a (possibly merged) sampler call: `batch` trajectories from start
    to goal (physical units; goal (d,), or (batch, d) for one per row), its own obstacles (on
    the model's device), guidance weights and noise generator. `refine`/`t_start`: see sample_flow. `deadline` is checked before every
    evaluation of the field; a merged call stops only once every task's deadline has passed
    (one task's does not stop the others; service.batching leaves out tasks already past theirs)."""

    start: np.ndarray
    goal: np.ndarray
    batch: int
    obstacles: ObstacleTensors
    collision_radius: float
    weights: GuidanceWeights
    generator: torch.Generator | None = None
    refine: Channels | None = None
    t_start: float = 0.0
    deadline: Deadline | None = None


# Every network call of the sampler sees exactly this many rows (the last chunk padded). The
# kernels pick their algorithm by shape: on the dev CPU a call of fewer than 16 rows rounds
# differently (~2e-6) from a larger one. At one fixed shape a row's result depends on that row
# alone, wherever it sits in the chunk, so a task gets the same bits alone or merged with others.
# 32 rows cost about what 25 (the default request) do. The traced network is traced at this shape.
NETWORK_ROWS = INFERENCE_ROWS


def evaluate_network(network: torch.nn.Module, x: torch.Tensor, t: float, cond: torch.Tensor) -> torch.Tensor:
    """f_theta(x, t, cond) for (B, C, H) states, in chunks of NETWORK_ROWS rows."""
    rows = x.shape[0]
    pad = -rows % NETWORK_ROWS
    if pad:
        x = torch.cat([x, x.new_zeros((pad, *x.shape[1:]))])
        cond = torch.cat([cond, cond.new_zeros((pad, *cond.shape[1:]))])
    tt = torch.full((x.shape[0],), t, dtype=x.dtype, device=x.device)
    with torch.inference_mode():
        out = [network(x[s:s + NETWORK_ROWS], tt[s:s + NETWORK_ROWS], cond[s:s + NETWORK_ROWS])
               for s in range(0, x.shape[0], NETWORK_ROWS)]
    return (out[0] if len(out) == 1 else torch.cat(out))[:rows]


class MergedField:
    """The tasks' posterior fields over their stacked rows: one network evaluation over all of
    them (evaluate_network), each task's guidance on its own rows."""

    def __init__(self, model: LoadedModel, fields: Sequence[PosteriorField], sizes: Sequence[int]):
        self.model, self.fields, self.sizes = model, tuple(fields), tuple(sizes)
        self.cond = torch.cat([f.cond for f in self.fields])

    def __call__(self, x: torch.Tensor, t: float) -> torch.Tensor:
        f = evaluate_network(self.model.inference_network(), x, t, self.cond)
        parts = []
        for field, xi, fi in zip(self.fields, x.split(self.sizes), f.split(self.sizes)):
            field.evaluations += 1
            parts.append(field.posterior(xi, fi, t))
        return parts[0] if len(parts) == 1 else torch.cat(parts)


@dataclass(frozen=True)
class _EveryDeadline:
    """The deadline of a merged call: passed once every task's has (then it raises the first's
    PlanInterrupted, models.budget)."""

    deadlines: tuple[Deadline, ...]

    def check(self) -> None:
        if all(d.expired() for d in self.deadlines):
            self.deadlines[0].check()


def prepare_task(model: LoadedModel, task: SamplingTask) -> tuple[PosteriorField, Projection, torch.Tensor, torch.Tensor]:
    """A task's field, inpainting projection, initial state (projected) and noise (also what
    models.distill integrates for its teacher's samples)."""
    norm = model.normalisation
    as_t = lambda v: torch.as_tensor(np.asarray(v, dtype=float), dtype=torch.float32, device=model.device)
    condition = Condition(norm.normalise_positions(as_t(task.start)), norm.normalise_positions(as_t(task.goal)),
                          task.batch)
    d = condition.start.shape[-1]
    noise = torch.randn((task.batch, 3 * d, model.horizon), generator=task.generator,
                        dtype=torch.float32).to(model.device)
    field = PosteriorField(model, condition, task.obstacles, task.collision_radius, task.weights)
    project = inpaint_endpoints(noise, condition, field.path)
    if task.refine is None:
        x0 = field.path.initial_state(noise)
    else:
        refine = task.refine
        data = norm.encode(*(torch.as_tensor(c, dtype=torch.float32, device=model.device)
                             for c in (refine.q, refine.qd, refine.qdd)))
        x0 = field.path.interpolant(noise, data, torch.full((task.batch,), float(task.t_start), device=model.device))
    return field, project, project(x0, task.t_start), noise


def sample_flow_batch(model: LoadedModel, tasks: Sequence[SamplingTask], steps: int, solver: Solver,
                      keep_states: bool = False) -> list[FlowSample]:
    """Several tasks of one model integrated together (same solver, steps and start time): one
    network evaluation over all their rows per solver stage. Each task draws its noise from its
    own generator and keeps its own guidance and inpainting, so its samples are the ones
    `sample_flow` gives it alone (tests/test_batching.py holds the two equal bit for bit)."""
    if not tasks:
        return []
    t_start = tasks[0].t_start
    if any(t.t_start != t_start for t in tasks):
        raise ValueError("merged sampling tasks must start at the same flow time")
    prepared = [prepare_task(model, task) for task in tasks]
    sizes = [task.batch for task in tasks]
    fields, projects = [p[0] for p in prepared], [p[1] for p in prepared]
    merged = MergedField(model, fields, sizes)

    def project(x: torch.Tensor, t: float) -> torch.Tensor:
        parts = [p(xi, t) for p, xi in zip(projects, x.split(sizes))]
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    x0 = prepared[0][2] if len(tasks) == 1 else torch.cat([p[2] for p in prepared])
    deadlines = [task.deadline for task in tasks]
    deadline = (None if any(d is None for d in deadlines) else
                deadlines[0] if len(deadlines) == 1 else _EveryDeadline(tuple(deadlines)))
    trace = integrate(merged, x0, steps, solver, project, keep_states, t_start, deadline)
    norm = model.normalisation
    samples = []
    for i, (field, final) in enumerate(zip(fields, trace.final.split(sizes))):
        d = field.cond.shape[1] // 2
        q, qd, qdd = norm.decode(final[:, :3 * d])
        positions = tuple((t, norm.decode(x.split(sizes)[i][:, :3 * d])[0].double().cpu().numpy())
                          for t, x in zip(trace.times, trace.states))
        samples.append(FlowSample(Channels(q.double().cpu(), qd.double().cpu(), qdd.double().cpu()),
                                  field.evaluations, positions))
    return samples


def sample_flow(model: LoadedModel, start: np.ndarray, goal: np.ndarray, batch: int, obstacles: ObstacleTensors,
                collision_radius: float, weights: GuidanceWeights, steps: int, solver: Solver,
                generator: torch.Generator | None = None, keep_states: bool = False,
                refine: Channels | None = None, t_start: float = 0.0,
                deadline: Deadline | None = None) -> FlowSample:
    """The one FlowMP sampling path (service, benchmark, paper tables, figures): `batch`
    trajectories from start to goal (physical units) through the posterior field, integrated
    from noise with `solver` in `steps` steps. `obstacles` live on the model's device. `goal`
    is (d,), or (batch, d): a goal per row (a pose goal's IK solutions share one call).

    `refine` (channels of `batch` trajectories, e.g. the fallback planner's paths) starts the
    flow at time `t_start` from the path's interpolant between fresh noise and those channels
    instead of from pure noise at t = 0: the field then redraws them as it would its own
    samples, keeping their route (the larger t_start, the closer). `deadline` is checked before
    every evaluation of the field."""
    task = SamplingTask(start, goal, batch, obstacles, collision_radius, weights, generator, refine,
                        0.0 if refine is None else float(t_start), deadline)
    return sample_flow_batch(model, [task], steps, solver, keep_states)[0]
