"""The fallback stage (ARCHITECTURE.md §5, step 6): when the field's batch holds fewer valid
trajectories than the request's `min_valid` and its deadline leaves time, OMPL RRT-Connect
plans paths among the same obstacles, and they go through the same finish as the field's
samples (fit -> polish -> time -> verify -> rank, the verdict Coal's and Ruckig's).

Each path becomes rest-to-rest channels: the polyline resampled at `path_horizon` phases
whose arc-length fraction follows the quintic smoothstep 10s^3 - 15s^4 + 6s^5 (at rest at
both ends), with its phase derivatives by finite differences, fitted with `path_control_points`
(twice the field's density: a maze corridor's corners need it), polished once per clearance
goal, and first as the polyline itself (at rest at each vertex, fitted tightly, unpolished),
which is slower but stays as free as the path where every polish fails. Optionally the field also
redraws each path `refine_copies` times from flow time `refine_t0` (the path's interpolant
with fresh noise, then the request's guided field to t = 1), and the ranking picks whichever is
best; measured on held-out maze2d queries the redraws answered no more queries and were best
in few (bench/fallback_study_maze2d*.md), so they are off by default.

RRT-Connect runs in forked children (baselines.ompl_forked), each seeded from the request's
seed, so a seeded request gives the same answer whatever ran before it in the process.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from .baselines.ompl_forked import plan_rrt_isolated_many
from .baselines.ompl_rrt import resample_path
from .deadline import PlanInterrupted
from .finish import FinishInputs, Verified, finish, fit_for_horizon
from .requests import Channels, Source, StageTimings
from .resolve import PlanInputError, ResolvedRequest
from .sampler import sample_flow
from .worlds import guidance_field

__all__ = ["FallbackSettings", "path_channels", "run_fallback"]

log = logging.getLogger("flowmp.fallback")


@dataclass(frozen=True)
class FallbackSettings:
    """paths_per_round RRT-Connect runs at once (one per core here), up to `rounds` rounds
    until enough valid trajectories exist; each run gets at most `time_limit_s` and never
    more than the deadline leaves after `finish_reserve_s` for the finish. Run j (counted over
    the rounds) searches towards goal j mod G and demands a clearance from the margins in turn
    (beyond a point robot's radius; the arm's world objects grown by it), their order flipped
    on each pass over the goals when G would pair each goal with one margin: a margin keeps
    paths away from the walls, and a run without one still finds the gaps only just wider
    than the robot (measured: maze2d with its extra obstacles has queries whose only way
    through keeps 1 mm)."""

    paths_per_round: int = 2
    # measured on held-out maze2d + extra queries the field left (23 of 100): margins (0.005, 0)
    # and polish goals (2 cm, 5 mm) answered 18; (0.002, 0) and (2 cm, 5 mm, 1 mm) 22, the gaps
    # the extra obstacles leave being 1-3 mm wider than the robot (maze2d alone: 11 of 11 both)
    margins: tuple[float, ...] = (0.002, 0.0)
    rounds: int = 2
    time_limit_s: float = 1.0
    # True: while one more valid trajectory is needed, keep only a round's first path in run order
    # (ompl_forked.plan_rrt_isolated_many), the runs ordered by margin, so the round ends when it is
    # in instead of waiting out a later run that fails at its time limit (the arm's run in a world
    # grown by 1 cm then answers only where the other finds nothing); False: every run's path, the round lasting
    # as long as its slowest run (the point robots': measured on 60 held-out maze2d + extra
    # queries, True shortened their fallback by 11% but lengthened the best motion of 4 of the 19
    # it answered, one from 7.8 to 21.8 s)
    first_path: bool = False
    path_horizon: int = 128
    path_control_points: int = 64
    # each path is polished once per clearance goal (ARCHITECTURE.md §5, step 1): the field's 2 cm
    # keeps paths off the walls, 5 mm and 1 mm let a path settle in a gap only just wider than the robot
    # (measured: 9 of the 12 maze2d + extra queries the default left unanswered, against 3)
    polish_margins: tuple[float, ...] = (0.02, 0.005, 0.001)
    # each path is also finished as the polyline itself, first: at rest at each vertex, fitted
    # tightly (256 phases, 128 control points: within 3 mrad), neither polished, smoothed nor
    # retimed; cheap to compute, a slow motion (the ranking prefers a polished one), but as free as the path (measured: a held-out cage +
    # extra query whose one RRT path every polish left colliding, the arm's covering spheres
    # reading -3 cm where Coal found the meshes clear; 128 / 64 or a smoothing still cut a corner)
    exact_path: bool = True
    exact_horizon: int = 256
    exact_control_points: int = 128
    polish_iterations: int = 60  # at least; the request's when it asks for more
    # the fallback's own polish step (models.polish), not the field's: an RRT path's clear stretches
    # keep their shape at 0.01 (measured on the Panda benchmark's OMPL rows, RRT-Connect + simplify
    # through a finish like this one: at the arm's field rate, 0.08 rad for 60 steps, 5-15 points fewer answered,
    # and more jerk, in every variant; on the 8 of 120 held-out cage, cage + extra and spheres queries
    # whose field alone failed, 4.1 valid fallback trajectories an answer against 3.1, the best one
    # 5.3 s against 6.1 s, normalised jerk 973 against 1245)
    polish_learning_rate: float = 0.01
    refine_copies: int = 0
    refine_t0: float = 0.6
    # OMPL's shortcutting per path, until it converges (0): a wall-clock bound would make a seeded
    # path depend on the machine's load; the deadline still holds, children are killed at it
    simplify_time_s: float = 0.0
    # kept for the finish of the paths: the exact polylines, then one batch of their polishes (15-70 ms
    # measured for a point robot's two polishes before they were batched; an estimate)
    finish_reserve_s: float = 0.15
    min_time_s: float = 0.02  # an RRT run shorter than this would only fail: skip the round

    @staticmethod
    def for_robot(robot) -> "FallbackSettings":
        """The point robots' defaults, or the arm's: 7-D searches need longer runs and more
        rounds, each towards other IK solutions of a pose goal (measured on held-out cage
        queries: 0.3-3 s to a reachable solution, none to some), the world objects grown by
        1 cm on one run of each round so its path is likelier to survive the finish (none on the
        other, first, for the gaps only just wide enough; with `first_path` the grown run's path is
        kept where the first run finds none), and a second of the finish reserved (its polish of 75
        spheres per configuration costs 0.3-0.8 s)."""
        if robot.is_point:
            return FallbackSettings()
        return FallbackSettings(margins=(0.0, 0.01), rounds=4, time_limit_s=1.5, finish_reserve_s=1.0,
                                polish_margins=(0.02, 0.005), first_path=True)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)  # 0 -> 1 with zero slope and curvature at both ends


def _stopping_at_vertices(path: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The polyline at phases s, each segment a rest-to-rest smoothstep over its share of the
    phase (its share of the length): the curve is the polyline itself, at rest at each vertex."""
    lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
    if not lengths.sum() > 0:
        return np.repeat(path[:1], len(s), axis=0)
    at = np.concatenate([[0.0], np.cumsum(lengths) / lengths.sum()])
    segment = np.clip(np.searchsorted(at, s, side="right") - 1, 0, len(path) - 2)
    span = np.maximum(at[segment + 1] - at[segment], 1e-12)
    local = _smoothstep(np.clip((s - at[segment]) / span, 0.0, 1.0))
    return path[segment] + local[:, None] * (path[segment + 1] - path[segment])


def path_channels(paths: list[np.ndarray], horizon: int, stop_at_vertices: bool = False) -> Channels:
    """Rest-to-rest channels (N, H, d) along each polyline (K, d), in phase units: the arc
    length follows one smoothstep (corners are rounded by the fit), or with `stop_at_vertices`
    one per segment (the fit then keeps to the polyline, within ~0.01 rad at 128 / 64)."""
    s = np.linspace(0.0, 1.0, horizon)
    if stop_at_vertices:
        q = np.stack([_stopping_at_vertices(np.asarray(p, dtype=np.float64), s) for p in paths])
    else:
        q = np.stack([resample_path(p, horizon, _smoothstep(s)) for p in paths])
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
                       guidance_field(robot, request.obstacles, model.device, request.guidance.margin),
                       robot.collision_radius, request.guidance, steps, request.solver,
                       torch.Generator().manual_seed(seed), refine=Channels(*map(repeat, (channels.q, channels.qd,
                                                                                           channels.qdd))),
                       t_start=t0, deadline=request.deadline)
    return flow.channels


@dataclass(frozen=True)
class FallbackOutcome:
    """The fallback's finished trajectories (source "fallback"), in one Verified batch per
    finish (per round: the exact polylines, then the polished paths, then any field redraws per
    goal), and per batch which of its trajectories (in sample order) are field redraws rather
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


def _reached(paths: list[np.ndarray], goals: np.ndarray) -> np.ndarray:
    """The index of the goal each path ends at (plan_rrt_connect ends a path exactly on one)."""
    return np.array([int(np.argmin(np.abs(goals - p[-1]).max(axis=1))) for p in paths], dtype=np.int64)


def run_fallback(request: ResolvedRequest, finish_inputs: FinishInputs, needed: int,
                 settings: FallbackSettings | None = None, goals: np.ndarray | None = None) -> FallbackOutcome:
    """Plan with RRT-Connect and finish the paths until `needed` valid trajectories are found,
    the rounds are spent or the deadline is near. `finish_inputs` are the planner's (same
    checker, fit, limits, length, polish). `goals` (G, d): configurations any of which will do
    (a pose goal's IK solutions; default the request's goal): each run searches towards one of
    them, in turn, and each path is finished towards the one it reached."""
    started = time.perf_counter()
    robot = request.robot
    settings = settings or FallbackSettings.for_robot(robot)
    goals = np.asarray(request.goal if goals is None else goals, dtype=np.float64).reshape(-1, robot.dof)
    verified, redrawn, paths = [], [], []
    found = 0
    for round_index in range(settings.rounds):
        budget, deadline = _round_budget(request, settings)
        if budget < settings.min_time_s:
            break
        runs = [round_index * settings.paths_per_round + k for k in range(settings.paths_per_round)]
        seeds = [(request.seed + 7919 * j) % (2**31 - 1) for j in runs]
        # each run searches towards its own goal, in turn: one RRT-Connect tree grown from all of a
        # pose goal's IK solutions at once stayed with the first (OMPL adds goal roots slowly) and
        # failed where a run to the third solution took 0.3 s (held-out cage queries)
        towards = [goals[j % len(goals)] for j in runs]
        # each pass over the goals shifts the margins by one where G would pair each goal with some only
        shift = math.gcd(len(goals), len(settings.margins)) > 1
        margins = [settings.margins[(j + (j // len(goals) if shift else 0)) % len(settings.margins)] for j in runs]
        first_path = settings.first_path and needed - found <= 1
        if first_path:  # the round waits for the runs before the one it keeps: the least demanding first
            order = sorted(range(len(runs)), key=lambda k: margins[k])
            seeds, towards, margins = ([x[k] for k in order] for x in (seeds, towards, margins))
        new = [p for p in plan_rrt_isolated_many(robot, request.obstacles, request.start, None, budget,
                                                  seeds, margins=margins, first_path=first_path, goals=towards,
                                                  deadline_monotonic=deadline,
                                                  simplify_time=settings.simplify_time_s,
                                                  cancelled=lambda: request.deadline.cancelled)
               if p is not None and len(p) >= 2]
        if request.deadline.cancelled:  # its children were killed: the plan answers TIMED_OUT
            raise PlanInterrupted(True)
        if not new:
            continue
        paths.extend(new)
        try:
            found += _finish_round(request, finish_inputs, settings, new, goals, seeds, verified, redrawn)
        except PlanInterrupted as interrupted:  # past the deadline: what was verified is the answer
            if interrupted.cancelled:
                raise
            break
        if found >= needed:
            break
    elapsed = (time.perf_counter() - started) * 1e3
    return FallbackOutcome(tuple(verified), tuple(redrawn), tuple(paths), StageTimings(fallback=elapsed))


def _finish_batch(channels: Channels, inputs: FinishInputs) -> list[tuple[Verified, np.ndarray]]:
    """(batch, its rows) finished: all rows at once, or at a fixed rate (`dt`) one row at a time,
    for a batch's rows x points are bounded like the request's own (models.resolve.
    check_fixed_rate_size): a row the bound refuses is left out (logged), not the request's error."""
    if inputs.dt is None:
        return [(finish(channels, inputs)[0], np.arange(channels.q.shape[0]))]
    out = []
    for i in range(channels.q.shape[0]):
        row = Channels(*(c[i:i + 1] for c in (channels.q, channels.qd, channels.qdd)))
        margins = inputs.polish.row_margins
        alone = replace(inputs, goal=inputs.goal[i] if np.ndim(inputs.goal) == 2 else inputs.goal,
                        polish=inputs.polish if margins is None else replace(inputs.polish, row_margins=(margins[i],)))
        try:
            out.append((finish(row, alone)[0], np.array([i])))
        except PlanInputError as refused:
            log.info("fallback: a path left out at dt %g s: %s", inputs.dt, refused.reason)
    return out


def _finish_round(request: ResolvedRequest, finish_inputs: FinishInputs, settings: FallbackSettings,
                  new: list[np.ndarray], goals: np.ndarray, seeds: list[int], verified: list, redrawn: list) -> int:
    """Finish a round's paths, each towards the goal it reached, into `verified` (and which
    trajectories are redraws into `redrawn`) as each batch is done, so that a deadline met
    between them keeps the earlier ones; returns how many paths became valid. The exact
    polylines go first, as one batch: they cost least (no polish) and fail least. Then every
    path once per clearance goal, all in one batch (a goal and a margin per row): a polish step
    costs about as much for a few rows as for one, the arm's most (0.4-0.65 s per one-path finish
    in novel Panda scenes); a deadline met during it loses all of its rows."""
    reached = _reached(new, goals)
    ours = replace(finish_inputs, source=Source.FALLBACK, goal=goals[reached])     # a goal per path
    answered = set()  # a path counts once towards min_valid, however many finishes made it valid

    def finish_and_keep(channels: Channels, inputs: FinishInputs, path_of_row: np.ndarray, is_redraw: bool = False):
        for batch, rows in _finish_batch(channels, inputs):
            verified.append(batch)
            redrawn.append(np.full(len(batch.trajectories), is_redraw))
            answered.update(int(path_of_row[r]) for r, t in zip(rows, batch.trajectories) if t.valid)

    paths = np.arange(len(new))
    if settings.exact_path:
        exact = replace(ours, fit=fit_for_horizon(settings.exact_horizon, settings.exact_control_points),
                        polish=replace(ours.polish, iterations=0), smooth=replace(ours.smooth, enabled=False),
                        retime=replace(ours.retime, enabled=False))
        finish_and_keep(path_channels(new, settings.exact_horizon, stop_at_vertices=True), exact, paths)
    if settings.polish_margins:
        # at least the fallback's own polish, unless the request turned polish off (0)
        iterations = finish_inputs.polish.iterations and max(settings.polish_iterations,
                                                             finish_inputs.polish.iterations)
        copies = len(settings.polish_margins)
        channels = path_channels(new, settings.path_horizon)
        rows = Channels(*(c.repeat(copies, 1, 1) for c in (channels.q, channels.qd, channels.qdd)))  # margin-major
        polished = replace(ours, goal=np.tile(ours.goal, (copies, 1)),
                           fit=fit_for_horizon(settings.path_horizon, settings.path_control_points),
                           polish=replace(ours.polish, iterations=iterations,
                                          learning_rate=settings.polish_learning_rate,
                                          row_margins=tuple(float(m) for m in np.repeat(settings.polish_margins,
                                                                                       len(new)))))
        finish_and_keep(rows, polished, np.tile(paths, copies))
    if settings.refine_copies > 0:  # the field's redraws live at the model's horizon, one goal at a time
        for g in sorted(set(reached.tolist())):
            index = paths[reached == g]
            redraws = _refined(replace(request, goal=goals[g]), path_channels([new[i] for i in index],
                                                                              request.model.horizon),
                               settings.refine_copies, settings.refine_t0,
                               seeds[0] ^ 0x5BD1E995)  # not the field's own noise again
            finish_and_keep(redraws, replace(ours, goal=goals[g]), np.repeat(index, settings.refine_copies),
                            True)  # copies-per-path in a row
    return len(answered)
