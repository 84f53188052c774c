"""OMPL RRT-Connect with path simplification for point robots (ARCHITECTURE.md §2: it seeds the
expert contexts that CMA-ES restarts do not solve; the benchmark reuses it as a baseline).

A state is valid when it is inside the robot's position limits and its analytic signed
distance to every obstacle exceeds `collision_radius + margin`. The distance is the formula
of `models.scenes.signed_distance` (spheres and axis-aligned boxes, exact), evaluated in
numpy for one point: OMPL calls the checker once per state, and the torch version costs
~30 us per call against ~5 us here (a test holds the two to each other). Motions are checked
by OMPL's discrete motion validator at a resolution of `resolution` x the space's extent
(0.002 x 2.83 = 5.7 mm in the 2-D unit square: maze walls are 50 mm thick, 70 mm with the
robot's radius and the margin). The Panda plans in joint space (RealVectorStateSpace(7) within
its joint limits) with `models.panda_world.PandaStateChecker` (Coal's verdict on one
configuration, self-collision included, the world objects grown by the margin), chosen by `models.worlds.state_checker`;
its motions are checked every 0.002 x 13.0 rad = 0.026 rad, so a path may still touch between
checks: the finish's polish and Coal's sub-stepped verdict decide (the fallback, ARCHITECTURE.md §5).

OMPL 2.x notes (Python bindings, nanobind):
- states come from `si.allocState()` and are indexed like lists; the validity callable must
  return a Python bool (a numpy bool is rejected);
- `ompl.util.RNG.setSeed` only takes effect before the process draws its first random
  number; afterwards OMPL logs an error and keeps its stream. `plan_rrt_connect` therefore
  seeds only the first call of a process, and `rng_started()` says whether a later seed
  would be ignored (models.experts runs each seeded plan in a freshly forked process).
- nanobind reports "leaked instances" at interpreter exit once OMPL objects were created;
  the message is harmless.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..robots import Robot
from ..oriented import SolidArrays
from ..scenes import Obstacle, Scene
from ..worlds import state_checker

__all__ = ["plan_rrt_connect", "resample_path", "path_length", "StateChecker", "rng_started"]

DEFAULT_MARGIN = 0.005
DEFAULT_RESOLUTION = 0.002

_rng_started = False


def rng_started() -> bool:
    """True once this process has drawn OMPL random numbers (a later RNG seed is ignored)."""
    return _rng_started


class StateChecker:
    """Validity of single states: within limits and analytic sdf > radius + margin. Every
    obstacle is held in its rounded-box form (centre c, half size h, radius r; a sphere has
    h = 0, a box r = 0): sdf = |max(|p - c| - h, 0)| + min(max_i(|p - c| - h)_i, 0) - r.
    For an oriented box or a cylinder that form is a box holding it (`exact_rounded_box`
    False), a lower bound on its distance: where the bound is near, its exact distance
    (`models.oriented.SolidArrays`) replaces it."""

    def __init__(self, robot: Robot, obstacles: Sequence[Obstacle], margin: float = DEFAULT_MARGIN):
        self.dim = robot.dof
        self.lower = np.asarray(robot.lower, dtype=np.float64)
        self.upper = np.asarray(robot.upper, dtype=np.float64)
        self.threshold = float(robot.collision_radius) + float(margin)
        obstacles = tuple(obstacles)
        forms = [o.rounded_box() for o in obstacles]
        self.centers = np.array([c for c, _, _ in forms], dtype=np.float64).reshape(-1, self.dim)
        self.half = np.array([h for _, h, _ in forms], dtype=np.float64).reshape(-1, self.dim)
        self.radii = np.array([r for _, _, r in forms], dtype=np.float64)
        self._rounded = bool(np.any(self.radii))  # all boxes (a maze): skip the radius arithmetic
        inexact = [i for i, o in enumerate(obstacles) if not o.exact_rounded_box]
        self._inexact = np.zeros(len(forms), dtype=bool)
        self._inexact[inexact] = True
        self._solids = SolidArrays.pack([obstacles[i] for i in inexact]) if inexact else None
        self._solid_index = np.cumsum(self._inexact) - 1   # obstacle -> its row in _solids
        self._lower, self._upper = self.lower.tolist(), self.upper.tolist()

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(..., d) -> (...): the same formula as models.scenes.signed_distance (+inf if empty)."""
        p = np.asarray(points, dtype=np.float64)
        if not len(self.radii):
            return np.full(p.shape[:-1], np.inf)
        q = np.abs(p[..., None, :] - self.centers) - self.half
        outside = np.sqrt(np.square(np.maximum(q, 0.0)).sum(axis=-1))
        dist = outside + np.minimum(q.max(axis=-1), 0.0) - self.radii
        if self._solids is not None:
            flat = dist.reshape(-1, len(self.radii))
            flat[:, self._inexact] = self._solids.distances(p.reshape(-1, self.dim))
        return dist.min(axis=-1)

    def valid_point(self, p) -> bool:
        """Within limits and sdf(p) > threshold, for one point (d,). Called once per OMPL
        state, so it avoids work on the far obstacles: an obstacle's distance is >=
        max_i(|p - c| - h)_i - r, and only those with that bound <= threshold need the full
        distance."""
        p = [float(x) for x in p]
        for x, lo, hi in zip(p, self._lower, self._upper):
            if not lo <= x <= hi:  # also rejects nan
                return False
        if not len(self.radii):
            return True
        thr = self.threshold
        q = np.abs(np.array(p) - self.centers)
        q -= self.half
        q_max = q.max(axis=1)
        bound = q_max - self.radii if self._rounded else q_max
        if bound.min() > thr:
            return True
        near = bound <= thr
        outside = np.maximum(q[near], 0.0)
        dist = np.sqrt(np.einsum("ij,ij->i", outside, outside)) + np.minimum(q_max[near], 0.0)
        if self._rounded:
            dist -= self.radii[near]
        if self._solids is not None and dist.min() <= thr:
            solid = self._inexact[near]
            if solid.any():
                rows = self._solid_index[np.flatnonzero(near)[solid]]
                dist[solid] = self._solids.distances(np.array([p]), rows)[0]
        return bool(dist.min() > thr)

    def __call__(self, state) -> bool:
        return self.valid_point([state[i] for i in range(self.dim)])


def _obstacles_of(scene_obstacles) -> tuple[Obstacle, ...]:
    if isinstance(scene_obstacles, Scene):
        return tuple(scene_obstacles.obstacles)
    return tuple(scene_obstacles)


def plan_rrt_connect(robot: Robot, scene_obstacles: Scene | Sequence[Obstacle], start, goal,
                     time_limit: float = 1.0, simplify: bool = True, seed: int | None = None,
                     margin: float = DEFAULT_MARGIN, resolution: float = DEFAULT_RESOLUTION,
                     simplify_time: float = 0.0) -> np.ndarray | None:
    """RRT-Connect from `start` to `goal` among the obstacles (a Scene or a sequence of
    Sphere/Box); returns the path's waypoints (K, d) (float64, first = start, last = goal),
    or None when no exact solution was found within `time_limit` seconds, or when start or
    goal is invalid (the arm: a margin that leaves start or every goal invalid is dropped and the
    run plans in Coal's own world). `goal` may also be several configurations (G, d), e.g. a pose goal's IK
    solutions: OMPL's GoalStates, whose tree grows from each valid one; the path then ends
    at whichever it reached (None when none is valid).

    simplify: OMPL's `simplifySolution` (shortcutting, B-spline smoothing, vertex reduction;
    `simplify_time` seconds, 0 = until it converges). seed: OMPL's global RNG seed, honoured
    on the first call of a process only (see the module notes).
    """
    global _rng_started
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    d = robot.dof
    start = np.asarray(start, dtype=np.float64).reshape(d)
    goals = np.asarray(goal, dtype=np.float64).reshape(-1, d)
    obstacles = _obstacles_of(scene_obstacles)
    checker = state_checker(robot, obstacles, margin)  # the Panda's: Coal (models.worlds)
    valid = lambda: goals[[checker.valid_point(g) for g in goals]] if checker.valid_point(start) else goals[:0]
    reachable = valid()
    if not len(reachable) and margin > 0 and not robot.is_point:  # an endpoint lies within the margin
        checker = state_checker(robot, obstacles, 0.0)
        reachable = valid()
    if not len(reachable):
        return None
    goals = reachable

    ou.setLogLevel(ou.LOG_ERROR)
    if seed is not None and not _rng_started:
        ou.RNG.setSeed(int(seed) % 2147483646 + 1)  # OMPL rejects 0
    _rng_started = True

    space = ob.RealVectorStateSpace(d)
    bounds = ob.RealVectorBounds(d)
    for i in range(d):
        bounds.setLow(i, float(robot.lower[i]))
        bounds.setHigh(i, float(robot.upper[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(checker)
    si.setStateValidityCheckingResolution(float(resolution))
    si.setup()
    ss = og.SimpleSetup(si)
    s_state = si.allocState()
    for i in range(d):
        s_state[i] = float(start[i])
    goal_states = ob.GoalStates(si)
    for g in goals:
        g_state = si.allocState()
        for i in range(d):
            g_state[i] = float(g[i])
        goal_states.addState(g_state)
    ss.setStartState(s_state)
    ss.setGoal(goal_states)
    ss.setPlanner(og.RRTConnect(si))
    ss.solve(float(time_limit))
    if not ss.haveExactSolutionPath():
        return None
    if simplify:
        ss.simplifySolution(float(simplify_time))
    path = ss.getSolutionPath()
    out = np.array([[s[i] for i in range(d)] for s in path.getStates()], dtype=np.float64)
    out[0], out[-1] = start, goals[np.argmin(np.abs(goals - out[-1]).max(axis=1))]  # the goal it reached, exactly
    return out


def path_length(path: np.ndarray) -> float:
    path = np.asarray(path, dtype=np.float64)
    return float(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())


def resample_path(path: np.ndarray, n: int, fractions: np.ndarray | None = None) -> np.ndarray:
    """(K, d) polyline -> (n, d) points at evenly spaced arc length (first and last kept),
    or at the given arc-length `fractions` in [0, 1] (then n is ignored)."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or len(path) < 1:
        raise ValueError(f"expected a (K, d) path, got shape {path.shape}")
    u = np.linspace(0.0, 1.0, n) if fractions is None else np.clip(np.asarray(fractions, dtype=np.float64), 0.0, 1.0)
    if len(path) == 1:
        return np.repeat(path, len(u), axis=0)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if not total > 0 or not math.isfinite(total):
        return np.repeat(path[:1], len(u), axis=0)
    target = u * total
    idx = np.clip(np.searchsorted(cum, target, side="right") - 1, 0, len(seg) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(seg[idx] > 0, (target - cum[idx]) / seg[idx], 0.0)
    out = path[idx] + np.clip(frac, 0.0, 1.0)[:, None] * (path[idx + 1] - path[idx])
    if fractions is None:
        out[0], out[-1] = path[0], path[-1]
    return out
