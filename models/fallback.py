"""The fallback stage (ARCHITECTURE.md §5, step 6): when the field's batch holds fewer valid
trajectories than the request's `min_valid` and its deadline leaves time, OMPL RRT-Connect
plans paths among the same obstacles, and they go through the same finish as the field's
samples (fit -> polish -> time -> verify -> rank, the verdict Coal's and Ruckig's).

Each path becomes rest-to-rest channels: the polyline resampled at `path_horizon` phases
whose arc-length fraction follows the quintic smoothstep 10s^3 - 15s^4 + 6s^5 (at rest at
both ends), with its phase derivatives by finite differences, fitted with `path_control_points`
(twice the field's density: a maze corridor's corners need it). Optionally the field also
redraws each path `refine_copies` times from flow time `refine_t0` (the path's interpolant
with fresh noise, then the request's guided field to t = 1), and the ranking picks whichever is
best; measured on held-out maze2d queries the redraws answered no more queries and were best
in few (bench/fallback_study_maze2d*.md), so they are off by default.

RRT-Connect runs in forked children (baselines.ompl_forked), each seeded from the request's
seed, so a seeded request gives the same answer whatever ran before it in the process.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from .baselines.ompl_forked import plan_rrt_isolated_many
from .baselines.ompl_rrt import resample_path
from .finish import FinishInputs, Verified, finish, fit_for_horizon
from .requests import Channels, Source, StageTimings
from .resolve import ResolvedRequest
from .sampler import sample_flow
from .worlds import guidance_field

__all__ = ["FallbackSettings", "path_channels", "run_fallback"]


@dataclass(frozen=True)
class FallbackSettings:
    """paths_per_round RRT-Connect runs at once (one per core here), up to `rounds` rounds
    until enough valid trajectories exist; each run gets at most `time_limit_s` and never
    more than the deadline leaves after `finish_reserve_s` for the finish. Run k of a round
    demands the clearance margins[k % len(margins)] beyond the robot's radius: a margin keeps
    paths away from the walls, and a run without one still finds the gaps only just wider
    than the robot (measured: maze2d with its extra obstacles has queries whose only way
    through keeps 1 mm)."""

    paths_per_round: int = 2
    margins: tuple[float, ...] = (0.005, 0.0)
    rounds: int = 2
    time_limit_s: float = 1.0
    # None: wait for every run of a round, so a seeded answer does not depend on which child
    # was faster; a number stops the others that long after a first path (faster, not seeded)
    settle_s: float | None = None
    path_horizon: int = 128
    path_control_points: int = 64
    # each path is polished once per clearance goal (ARCHITECTURE.md §5, step 1): the field's 2 cm
    # keeps paths off the walls, 5 mm lets a path settle in a gap only just wider than the robot
    # (measured: 9 of the 12 maze2d + extra queries the default left unanswered, against 3)
    polish_margins: tuple[float, ...] = (0.02, 0.005)
    polish_iterations: int = 60  # at least; the request's when it asks for more
    refine_copies: int = 0
    refine_t0: float = 0.6
    # OMPL's shortcutting per path, until it converges (0): a wall-clock bound would make a seeded
    # path depend on the machine's load; the deadline still holds, children are killed at it
    simplify_time_s: float = 0.0
    finish_reserve_s: float = 0.1  # kept for the finish of the paths (measured: 15-70 ms)
    min_time_s: float = 0.02  # an RRT run shorter than this would only fail: skip the round


def path_channels(paths: list[np.ndarray], horizon: int) -> Channels:
    """Rest-to-rest channels (N, H, d) along each polyline (K, d), in phase units."""
    s = np.linspace(0.0, 1.0, horizon)
    fraction = s**3 * (10.0 - 15.0 * s + 6.0 * s**2)  # 0 -> 1 with zero slope and curvature at both ends
    q = np.stack([resample_path(p, horizon, fraction) for p in paths])
    step = 1.0 / (horizon - 1)
    qd = np.gradient(q, step, axis=1)
    qdd = np.gradient(qd, step, axis=1)
    qd[:, [0, -1]] = 0.0
    qdd[:, [0, -1]] = 0.0
    return Channels(*(torch.as_tensor(c, dtype=torch.float64) for c in (q, qd, qdd)))


def _refined(request: ResolvedRequest, channels: Channels, copies: int, t0: float, seed: int) -> Channels:
    """`copies` field redraws of each path from flow time t0 (same guidance as the request)."""
    model, robot = request.model, request.robot
    repeat = lambda c: c.repeat_interleave(copies, dim=0)
    steps = max(1, round(request.steps * (1.0 - t0)))
    flow = sample_flow(model, request.start, request.goal, channels.q.shape[0] * copies,
                       guidance_field(robot, request.obstacles, model.device),
                       robot.collision_radius, request.guidance, steps, request.solver,
                       torch.Generator().manual_seed(seed), refine=Channels(*map(repeat, (channels.q, channels.qd,
                                                                                           channels.qdd))),
                       t_start=t0, deadline=request.deadline)
    return flow.channels


@dataclass(frozen=True)
class FallbackOutcome:
    """The fallback's finished trajectories (source "fallback"), in one Verified batch per
    round, and per batch which of its trajectories (in sample order) are field redraws rather
    than the paths themselves; the RRT paths it found, and its wall time."""

    verified: tuple[Verified, ...]
    redrawn: tuple[np.ndarray, ...]
    paths: tuple[np.ndarray, ...]
    timing: StageTimings


def _round_budget(request: ResolvedRequest, settings: FallbackSettings) -> tuple[float, float | None]:
    """An RRT-Connect run's time limit for this round, and the deadline its children must not
    outlive (time.monotonic clock; None without a deadline), both short of the request's
    deadline by the finish's reserve."""
    remaining = request.deadline.remaining()  # 0 once cancelled: no round starts
    if remaining is None:
        return settings.time_limit_s, None
    left = remaining - settings.finish_reserve_s
    # where the deadline binds, the search gets 80% of what is left: the child still simplifies
    budget = (settings.time_limit_s if left >= settings.time_limit_s
              else left if left < settings.min_time_s else max(settings.min_time_s, 0.8 * left))
    return budget, time.monotonic() + left


def run_fallback(request: ResolvedRequest, finish_inputs: FinishInputs, needed: int,
                 settings: FallbackSettings = FallbackSettings()) -> FallbackOutcome:
    """Plan with RRT-Connect and finish the paths until `needed` valid trajectories are found,
    the rounds are spent or the deadline is near. `finish_inputs` are the planner's (same
    checker, fit, limits, length, polish)."""
    started = time.perf_counter()
    robot, horizon = request.robot, request.model.horizon
    verified, redrawn, paths = [], [], []
    found = 0
    for round_index in range(settings.rounds):
        budget, deadline = _round_budget(request, settings)
        if budget < settings.min_time_s:
            break
        seeds = [(request.seed + 7919 * (round_index * settings.paths_per_round + k)) % (2**31 - 1)
                 for k in range(settings.paths_per_round)]
        margins = [settings.margins[k % len(settings.margins)] for k in range(settings.paths_per_round)]
        new = [p for p in plan_rrt_isolated_many(robot, request.obstacles, request.start, request.goal, budget,
                                                  seeds, margins=margins, settle_s=settings.settle_s,
                                                  deadline_monotonic=deadline,
                                                  simplify_time=settings.simplify_time_s,
                                                  cancelled=lambda: request.deadline.cancelled)
               if p is not None and len(p) >= 2]
        if not new:
            continue
        paths.extend(new)
        fit = fit_for_horizon(settings.path_horizon, settings.path_control_points)
        channels = path_channels(new, settings.path_horizon)
        # at least the fallback's own polish, unless the request turned polish off (0)
        iterations = finish_inputs.polish.iterations and max(settings.polish_iterations, finish_inputs.polish.iterations)
        ours = replace(finish_inputs, source=Source.FALLBACK)
        batches = [(finish(channels, replace(ours, fit=fit, polish=replace(
            ours.polish, iterations=iterations, margin=margin)))[0], False)
                   for margin in settings.polish_margins]
        if settings.refine_copies > 0:  # the field's redraws live at the model's horizon
            redraws = _refined(request, path_channels(new, horizon), settings.refine_copies, settings.refine_t0,
                               seeds[0] ^ 0x5BD1E995)  # not the field's own noise again
            batches.append((finish(redraws, ours)[0], True))
        answered_paths = set()  # a path counts once towards min_valid, however many finishes made it valid
        for batch, is_redraw in batches:
            verified.append(batch)
            redrawn.append(np.full(len(batch.trajectories), is_redraw))
            per_path = settings.refine_copies if is_redraw else 1  # redraws come copies-per-path in a row
            answered_paths |= {i // per_path for i, t in enumerate(batch.trajectories) if t.valid}
        found += len(answered_paths)
        if found >= needed:
            break
    elapsed = (time.perf_counter() - started) * 1e3
    return FallbackOutcome(tuple(verified), tuple(redrawn), tuple(paths), StageTimings(fallback=elapsed))
