"""One context of the expert dataset: draw (start, goal), optimise via-points by CMA-ES
(restarts, then RRT seeds), keep the distinct optima Coal accepts, add checked noisy copies.

A point robot draws its context in free space and measures distances as a point (CappedField,
collision.CollisionChecker); an arm (the Panda) takes its context from a seeded scene instance
and measures with its covering spheres and Coal (`experts/panda.py`, ARCHITECTURE.md §2)."""
from __future__ import annotations

import io
import json
import math
import os
import time
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np
import torch

from ..robots import Robot
from ..scenes import Obstacle, random_scene
from ..splines import via_point_operators
from .config import ExpertConfig
from .cost import CappedField, ViaPointProblem, hinge_level
from ..baselines.ompl_forked import plan_rrt_isolated

__all__ = ["ContextResult", "solve_context"]


def _phase_profile(s: np.ndarray) -> np.ndarray:
    """Arc-length fraction at phase s of a rest-to-rest minimum-jerk motion."""
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s ** 2)


def _via_phases(n_via: int) -> np.ndarray:
    return np.arange(1, n_via + 1) / (n_via + 1)


def _initial_guesses(problem: ViaPointProblem, cfg: ExpertConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """Restart means (n_via, d). `candidates` curves - the straight line and lateral bends
    of random side, amplitude and shape (one or two lobes, in 3-D along random normals) -
    are scored in one cost call; the cheapest `restarts` of them that are pairwise distinct
    (max pointwise distance >= 2 x distinct) start CMA-ES. The line is always tried first."""
    start, goal = problem.start, problem.goal
    d = len(start)
    s = _via_phases(cfg.n_via)
    delta = goal - start
    dist = float(np.linalg.norm(delta))
    line = start + np.outer(_phase_profile(s), delta)
    axis = delta / max(dist, 1e-9)
    count = max(cfg.candidates, cfg.restarts) - 1
    if d == 2:
        normals = np.array([-axis[1], axis[0]])[None] * rng.choice([-1.0, 1.0], size=(count, 1))
    else:
        v = rng.normal(size=(count, d))
        v -= (v @ axis)[:, None] * axis
        normals = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
    amp = rng.uniform(*cfg.bend, size=(count, 1)) * dist
    lobe2 = rng.uniform(-0.6, 0.6, size=(count, 1)) * (rng.random((count, 1)) < 0.5)
    shape = np.sin(np.pi * s)[None] + lobe2 * np.sin(2.0 * np.pi * s)[None]        # (count, n)
    bends = line[None] + (amp * shape)[..., None] * normals[:, None, :]
    guesses = np.concatenate([line[None], bends])                                    # (count + 1, n, d)
    cost = problem.cost(guesses.reshape(len(guesses), -1))
    curves = problem.curve(guesses.reshape(len(guesses), -1))
    order = [0] + [int(i) + 1 for i in np.argsort(cost[1:], kind="stable")]
    chosen: list[int] = []
    for i in order:
        if len(chosen) == cfg.restarts:
            break
        if all(np.abs(curves[i] - curves[j]).max() >= 2 * cfg.distinct for j in chosen):
            chosen.append(i)
    for i in order:  # too few distinct ones: fill up with the next cheapest
        if len(chosen) == cfg.restarts:
            break
        if i not in chosen:
            chosen.append(i)
    return [guesses[i] for i in chosen]


def _cmaes(problem: ViaPointProblem, means: Sequence[np.ndarray], sigma: float, seeds: Sequence[int],
           cfg: ExpertConfig) -> list[tuple[np.ndarray, float]]:
    """Independent CMA-ES runs, one per initial mean (n_via, d), stepped in lockstep so that
    every generation scores all runs' populations in one cost call. A run stops after
    `patience` generations without a relative gain of `tol`, when CMA-ES says so, or after
    `max_generations`. Returns (best via-points (n_via, d), best cost) per run.

    No box bounds on the search: the position-limit hinge keeps the curve inside the
    limits (bounds would constrain only the via-points, and cost a feasibility test per
    sample)."""
    from cmaes import CMA

    kw = {"population_size": cfg.popsize} if cfg.popsize else {}
    runs = []
    for mean, seed in zip(means, seeds):
        x0 = np.asarray(mean, dtype=np.float64).reshape(-1)
        f0 = float(problem.cost(x0[None])[0])
        runs.append({"opt": CMA(mean=x0, sigma=sigma, seed=int(seed), **kw), "x": x0, "f": f0, "ref": f0,
                     "gain": 0, "active": True})
    for gen in range(cfg.max_generations):
        active = [r for r in runs if r["active"]]
        if not active:
            break
        xs = [np.stack([r["opt"].ask() for _ in range(r["opt"].population_size)]) for r in active]
        fs = np.split(problem.cost(np.concatenate(xs)), np.cumsum([len(x) for x in xs])[:-1])
        for r, x, f in zip(active, xs, fs):
            r["opt"].tell(list(zip(x, f)))
            i = int(np.argmin(f))
            if f[i] < r["f"]:
                r["f"], r["x"] = float(f[i]), x[i]
            if r["f"] < r["ref"] - cfg.tol * abs(r["ref"]):
                r["ref"], r["gain"] = r["f"], gen
            elif gen - r["gain"] >= cfg.patience or (gen % 10 == 9 and r["opt"].should_stop()):
                r["active"] = False
    return [(r["x"].reshape(problem.n, problem.d), r["f"]) for r in runs]


def _spline(start, goal, via: np.ndarray, length: int, orders=(0,)) -> list[np.ndarray]:
    """Via-points (..., n, d) -> [S^(k) (..., length, d) for k in orders]."""
    ops = via_point_operators(via.shape[-2], length)
    pts = np.concatenate([np.broadcast_to(start, via.shape[:-2] + (1, via.shape[-1])), via,
                          np.broadcast_to(goal, via.shape[:-2] + (1, via.shape[-1]))], axis=-2)
    return [ops[k] @ pts for k in orders]


def _exact_ok(checker, robot: Robot, start, goal, via: np.ndarray, horizon: int, substeps: int):
    """Coal verdict and limits for splines with via-points (M, n, d).

    Two paths are checked (each with the checker's own sub-steps of robot.check_step): the
    spline at (H - 1) * substeps + 1 phases, i.e. the curve itself, and its H waypoints, the
    polyline a dataset trajectory is (it cuts corners of the curve). Returns ok (M,) and the
    smaller of the two minimum clearances (M,)."""
    from ..verify import positions_within_limits

    (q,) = _spline(start, goal, via, (horizon - 1) * substeps + 1)
    dense = checker.check(q)
    coarse = checker.check(q[:, ::substeps])
    ok = dense.collision_free & coarse.collision_free & positions_within_limits(robot, q)
    clearance = np.minimum(np.asarray(dense.min_clearance, dtype=np.float64),
                           np.asarray(coarse.min_clearance, dtype=np.float64))
    return ok, clearance


_ARRAY_FIELDS = ("start", "goal", "q", "qd", "qdd")  # of ContextResult; the rest travels as JSON


@dataclass(frozen=True)
class ContextResult:
    """Result of one context. q, qd, qdd: (M, H, d) float32 kept copies (M may be 0)."""

    index: int
    start: np.ndarray
    goal: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    optima: int                 # distinct collision-free optima kept
    solved_by: str | None       # "cmaes", "rrt" or None
    copies_tried: int
    copies_kept: int
    min_clearance: float        # smallest clearance over the kept copies (inf if none)
    optimum_clearance: tuple[float, ...]
    seconds: float              # wall-clock
    cpu_seconds: float          # CPU time of this process and its RRT children
    obstacles: tuple[dict, ...] = ()   # the context's own field (scene "random", every Panda context)
    family: str | None = None          # a Panda context: its scene family and instance seed
    scene_seed: int | None = None

    def to_bytes(self) -> bytes:
        """np.savez bytes: the arrays as they are, everything else as one JSON string. This
        is how a worker process hands the result back: no pickle crosses the boundary."""
        scalars = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _ARRAY_FIELDS}
        buffer = io.BytesIO()
        np.savez(buffer, scalars=np.array(json.dumps(scalars)), **{n: getattr(self, n) for n in _ARRAY_FIELDS})
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "ContextResult":
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {n: z[n] for n in _ARRAY_FIELDS}
            scalars = json.loads(str(z["scalars"]))
        scalars["optimum_clearance"] = tuple(scalars["optimum_clearance"])
        scalars["obstacles"] = tuple(scalars["obstacles"])
        return cls(**arrays, **scalars)


def _cpu_time() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _sample_free(rng, robot: Robot, field: CappedField, cfg: ExpertConfig, count: int = 256) -> np.ndarray:
    lo, hi = robot.lower + cfg.context_margin, robot.upper - cfg.context_margin
    p = rng.uniform(lo, hi, size=(count, robot.dof))
    sdf = field(torch.as_tensor(p, dtype=torch.float32)).numpy().astype(np.float64)
    return p[sdf - robot.collision_radius > cfg.context_margin]


def _draw_context(rng, robot: Robot, field: CappedField, cfg: ExpertConfig, attempts: int = 64):
    for _ in range(attempts):
        free = _sample_free(rng, robot, field, cfg)
        if len(free) < 2:
            continue
        start = free[0]
        far = free[1:][np.linalg.norm(free[1:] - start, axis=1) >= cfg.min_distance]
        if len(far):
            return start, far[0]
    return None


def solve_context(robot: Robot, obstacles: Sequence[Obstacle] | None, index: int, seed: int,
                  per_context: int, horizon: int, cfg: ExpertConfig, scene: str | None = None) -> ContextResult:
    """Draw context `index` of the dataset seeded `seed` and solve it. A point robot: obstacles
    None means a fresh `random_scene` for this context. The Panda: obstacles are None and
    `scene` (a Panda scene family or 'panda-random') gives the context's scene instance, whose
    picking query is the start and goal."""
    t0, c0 = time.perf_counter(), _cpu_time()
    ss = np.random.SeedSequence([int(seed), int(index)])
    scene_ss, ctx_ss, cma_ss, noise_ss, rrt_ss = ss.spawn(5)
    own, source = (), {}
    d = robot.dof
    empty = np.zeros((0, horizon, d), dtype=np.float32)

    def result(start, goal, q=empty, qd=empty, qdd=empty, optima=0, solved_by=None, tried=0, kept=0,
               min_clear=math.inf, opt_clear=()):
        return ContextResult(index, np.asarray(start, dtype=np.float32), np.asarray(goal, dtype=np.float32),
                             q, qd, qdd, optima, solved_by, tried, kept, float(min_clear), tuple(opt_clear),
                             time.perf_counter() - t0, _cpu_time() - c0, own, **source)

    if robot.is_point:
        from ..collision import CollisionChecker

        if obstacles is None:
            obstacles = random_scene(robot.dof, np.random.default_rng(scene_ss)).obstacles
            own = tuple(o.to_dict() for o in obstacles)
        obstacles = tuple(obstacles)
        field = CappedField(obstacles, robot.dof)
        ctx = _draw_context(np.random.default_rng(ctx_ss), robot, field, cfg)
        if ctx is None:
            nan = np.full(d, np.nan)
            return result(nan, nan)
        start, goal = ctx
        problem = ViaPointProblem(robot, obstacles, start, goal, cfg)
        checker = CollisionChecker(robot, obstacles)
        floor_of = lambda level: level  # noqa: E731 - contexts are drawn 0.03 clear: no end is closer
    else:
        from .panda import PandaExactCheck, PandaSphereField, panda_context

        if obstacles is not None:
            raise ValueError("a Panda context takes its obstacles from its scene instance: pass obstacles=None")
        context = panda_context(scene, index, scene_ss)
        source = {"family": context.family, "scene_seed": context.scene_seed}
        if context.instance is None:
            nan = np.full(d, np.nan)
            return result(nan, nan)
        obstacles = tuple(context.instance.obstacles)
        own = tuple(o.to_dict() for o in obstacles)
        start = np.asarray(context.instance.query.start, dtype=np.float64)
        goal = np.asarray(context.instance.query.goal, dtype=np.float64)
        field = PandaSphereField(obstacles, cap=hinge_level(robot, cfg))
        problem = ViaPointProblem(robot, obstacles, start, goal, cfg, field=field)
        checker = PandaExactCheck(obstacles, robot.check_step)
        ends = float(checker.clearance(np.stack([start, goal]))[0].min())
        # a picking goal may sit closer to an object than any threshold (the spheres overlap
        # what the hand clears): a trajectory may come as close as its closer end, less min_clearance
        floor_of = lambda level: min(level, ends - cfg.min_clearance)  # noqa: E731
    cma_seeds = cma_ss.generate_state(cfg.restarts + cfg.rrt_seeds)
    guess_rng = np.random.default_rng(cma_ss.spawn(1)[0])

    # 1-2. restarts, then RRT seeds if none is collision free
    candidates = _cmaes(problem, _initial_guesses(problem, cfg, guess_rng), cfg.sigma0,
                        cma_seeds[:cfg.restarts], cfg)
    solved_by = "cmaes"
    vias = np.stack([v for v, _ in candidates])
    ok, clear = _exact_ok(checker, robot, start, goal, vias, horizon, cfg.check_substeps)
    ok &= clear >= floor_of(cfg.min_clearance)
    if not ok.any() and cfg.rrt_seeds > 0:
        from ..baselines.ompl_rrt import resample_path

        solved_by = "rrt"
        s_via = _via_phases(cfg.n_via)
        phases = (1.0 - cfg.seed_profile) * s_via + cfg.seed_profile * _phase_profile(s_via)
        means = []
        for k, rrt_seed in enumerate(rrt_ss.generate_state(cfg.rrt_seeds)):
            # the arm's seeds in Coal's own world (no margin): the exact filter below judges them
            path = plan_rrt_isolated(robot, obstacles, start, goal, cfg.rrt_time, int(rrt_seed), cfg.rrt_resolution,
                                     margin=None if robot.is_point else 0.0)
            if path is not None:
                means.append(resample_path(path, cfg.n_via, fractions=phases))
        candidates = _cmaes(problem, means, cfg.rrt_sigma0, cma_seeds[cfg.restarts:], cfg) if means else []
        if candidates:
            vias = np.stack([v for v, _ in candidates])
            ok, clear = _exact_ok(checker, robot, start, goal, vias, horizon, cfg.check_substeps)
            ok &= clear >= floor_of(cfg.min_clearance)
        else:
            ok = np.zeros(0, dtype=bool)
    if not ok.any():
        return result(start, goal)

    # distinct optima, cheapest first
    costs = np.array([c for _, c in candidates])
    curves = problem.curve(vias.reshape(len(vias), -1))
    keep: list[int] = []
    for i in np.argsort(costs):
        if not ok[i] or costs[i] > cfg.max_cost_ratio * costs[keep[0] if keep else i]:
            continue
        if all(np.abs(curves[i] - curves[j]).max() >= cfg.distinct for j in keep):
            keep.append(int(i))

    # 3. noisy copies, exact check
    noise_rng = np.random.default_rng(noise_ss)
    copies = []
    for i in keep:
        # the clearance margin a copy may spend: all of it for a point robot (its threshold is
        # met), for the Panda what lies above its threshold (noise_fraction in rad per metre)
        margin = float(clear[i]) if robot.is_point else float(clear[i]) - floor_of(cfg.min_clearance)
        sigma = min(cfg.noise_max, cfg.noise_fraction * max(margin, 0.0))
        copies.append(vias[i] + sigma * noise_rng.normal(size=(per_context,) + vias[i].shape))
    copies = np.concatenate(copies) if copies else np.zeros((0, cfg.n_via, d))
    tried = len(copies)
    if tried:
        ok_c, clear_c = _exact_ok(checker, robot, start, goal, copies, horizon, cfg.check_substeps)
        ok_c &= clear_c >= floor_of(cfg.copy_min_clearance)
        copies, clear_c = copies[ok_c], clear_c[ok_c]
    else:
        clear_c = np.zeros(0)

    # 4. evaluate at H phases; endpoints exact
    q, qd, qdd = _spline(start, goal, copies, horizon, orders=(0, 1, 2))
    q[:, 0], q[:, -1] = start, goal
    qd[:, [0, -1]] = 0.0
    qdd[:, [0, -1]] = 0.0
    return result(start, goal, q.astype(np.float32), qd.astype(np.float32), qdd.astype(np.float32),
                  optima=len(keep), solved_by=solved_by, tried=tried, kept=len(copies),
                  min_clear=float(clear_c.min()) if len(clear_c) else math.inf,
                  opt_clear=[float(clear[i]) for i in keep])


