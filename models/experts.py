"""Expert trajectories for training the motion field (DESIGN 2.2).

For each context (start, goal):
1. a rest-to-rest interpolating quintic spline runs from start to goal through `n_via`
   interior via-points at the phases s_i = i / (n_via + 1); for fixed n_via the curve is
   linear in the via-points (`splines.via_point_operators`), so a whole CMA-ES population is
   one matrix product;
2. CMA-ES optimises the via-points against a dense (128-point) phase integral of a
   collision hinge on the analytic signed distance, a position-limit hinge, path length and
   smoothness (|Q''|^2). Several restarts from a straight line and random lateral bends find
   different homotopy classes; OMPL RRT-Connect seeds the contexts that no restart solves
   (its simplified path, resampled at the via-point phases, is the initial mean);
3. every distinct optimum that Coal finds collision free (and within limits) gets
   `per_context` noisy copies (independent Gaussian noise on every via-point, sigma well
   below the optimum's clearance); copies that fail the exact Coal check are dropped;
4. kept splines are evaluated at H phases with their first and second phase derivatives.

Each context draws from its own seed, derived from (seed, context index), so a dataset does
not depend on the number of workers. OMPL's global RNG can only be seeded once per process,
so each seeded RRT call runs in a freshly forked process (`_rrt_isolated`) from a process
that never draws OMPL random numbers itself; generate_dataset warns when the calling process
already has (then RRT-seeded contexts are not reproducible).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import multiprocessing as mp
import os
import pickle
import subprocess
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .robots import Robot, get_robot
from .scenes import Box, Obstacle, Sphere, load_scene, random_scene
from .splines import via_point_operators

__all__ = ["ExpertSet", "ExpertConfig", "ContextResult", "generate_dataset", "solve_context",
           "default_config", "summary", "SCENE_DEFAULTS", "code_version"]

FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------------
# The dataset record
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ExpertSet:
    """Expert trajectories of one (robot, scene).

    q, qd, qdd: (N, H, d) float32 positions and phase derivatives dQ/ds, d2Q/ds2
                (s_k = k / (H - 1) in [0, 1]); rest to rest: qd = qdd = 0 at both ends.
    start, goal: (N, d) float32, equal to q[:, 0] and q[:, -1].
    context:    (N,) int64 index of the (start, goal) context the trajectory solves (its
                index among all contexts drawn, solved or not).
    metadata:   JSON-serialisable dict: robot, scene, horizon, seed, n_via, contexts,
                contexts_solved, per_context, counts, noise, code_version, created, config,
                and for scene "random" the obstacles of every context (context_obstacles).
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    context: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.q.shape[1])

    @property
    def dim(self) -> int:
        return int(self.q.shape[2])

    def save(self, path) -> None:
        """One compressed .npz at exactly `path`; metadata as a one-element JSON string
        array, so that `np.load(path, allow_pickle=False)` reads everything."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            np.savez_compressed(
                fh, q=self.q.astype(np.float32), qd=self.qd.astype(np.float32), qdd=self.qdd.astype(np.float32),
                start=self.start.astype(np.float32), goal=self.goal.astype(np.float32),
                context=self.context.astype(np.int64),
                metadata=np.array([json.dumps(self.metadata, sort_keys=True)]),
                format_version=np.array([FORMAT_VERSION], dtype=np.int64))

    @staticmethod
    def load(path) -> "ExpertSet":
        with np.load(Path(path), allow_pickle=False) as z:
            version = int(z["format_version"][0]) if "format_version" in z.files else FORMAT_VERSION
            if version != FORMAT_VERSION:
                raise ValueError(f"{path}: expert-set format {version}, expected {FORMAT_VERSION}")
            return ExpertSet(q=z["q"], qd=z["qd"], qdd=z["qdd"], start=z["start"], goal=z["goal"],
                             context=z["context"], metadata=json.loads(str(z["metadata"][0])))

    def reversed(self) -> "ExpertSet":
        """The same motions run backwards: s -> 1 - s, so Q and Q'' reverse, Q' reverses
        and changes sign; start and goal swap."""
        meta = dict(self.metadata)
        meta["reversed"] = not bool(meta.get("reversed", False))
        return ExpertSet(q=self.q[:, ::-1].copy(), qd=-self.qd[:, ::-1].copy(), qdd=self.qdd[:, ::-1].copy(),
                         start=self.goal.copy(), goal=self.start.copy(), context=self.context.copy(), metadata=meta)

    def at_horizon(self, horizon: int) -> "ExpertSet":
        """The same splines sampled at `horizon` waypoints. Every expert is the interpolating
        quintic through its (n_via + 2) via-points, so the via-points are recovered exactly by
        least squares from the stored samples and re-evaluated (DESIGN 2.2)."""
        if horizon == self.horizon:
            return self
        n_via = int(self.metadata.get("n_via", 0))
        if n_via < 1 or n_via + 2 > self.horizon:
            raise ValueError(f"cannot resample: the dataset's metadata has no usable n_via ({n_via})")
        d0, _, _ = via_point_operators(n_via, self.horizon)
        n, _, d = self.q.shape
        flat = self.q.astype(np.float64).transpose(1, 0, 2).reshape(self.horizon, n * d)
        pts = np.linalg.lstsq(d0, flat, rcond=None)[0]  # (n_via + 2, N * d)
        ops = via_point_operators(n_via, horizon)
        q, qd, qdd = ((op @ pts).reshape(horizon, n, d).transpose(1, 0, 2).astype(np.float32) for op in ops)
        meta = dict(self.metadata, horizon=horizon, resampled_from=self.horizon)
        return ExpertSet(q=q, qd=qd, qdd=qdd, start=self.start.copy(), goal=self.goal.copy(),
                         context=self.context.copy(), metadata=meta)

    def with_reversed(self) -> "ExpertSet":
        """This set followed by its reversal (twice the trajectories, DESIGN 2.2)."""
        rev = self.reversed()
        meta = dict(self.metadata)
        meta["with_reversed"] = True
        return ExpertSet(q=np.concatenate([self.q, rev.q]), qd=np.concatenate([self.qd, rev.qd]),
                         qdd=np.concatenate([self.qdd, rev.qdd]), start=np.concatenate([self.start, rev.start]),
                         goal=np.concatenate([self.goal, rev.goal]), context=np.concatenate([self.context, rev.context]),
                         metadata=meta)


# ---------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ExpertConfig:
    """Parameters of the expert generator (defaults for open 2-D/3-D scenes).

    Distances are in the robot's position units, weights multiply phase integrals
    (means over the dense curve)."""

    n_via: int = 8                 # interior via-points
    dense: int = 128               # curve points for the CMA-ES cost
    context_margin: float = 0.03   # start / goal: sdf - radius > this, and this far inside the limits
    min_distance: float = 1.0      # |goal - start| >= this
    hard_margin: float = 0.015     # collision hinge (big weight) active below sdf = radius + this
    hinge_margin: float = 0.05     # clearance hinge (moderate weight) active below sdf = radius + this
    limit_margin: float = 0.01     # position-limit hinge (in the collision hinge) this far inside the limits
    w_collision: float = 3000.0    # collision hinge line integral (an exact penalty: >> length gradient)
    w_worst: float = 300.0         # deepest collision hinge value along the curve
    w_clearance: float = 30.0      # clearance hinge line integral (prefers clearance, never dominates)
    w_length: float = 1.0
    w_smooth: float = 1e-2         # weight of the integral of |Q''|^2
    restarts: int = 4              # CMA-ES restarts from a straight line and random bends
    candidates: int = 64           # initial curves scored to pick the restarts' means
    bend: tuple[float, float] = (0.05, 0.7)  # lateral bend amplitude range (x |goal - start|)
    sigma0: float = 0.2            # CMA-ES initial step size
    popsize: int = 0               # 0: CMA-ES default 4 + 3 ln(dim)
    max_generations: int = 250
    patience: int = 20             # stop after this many generations without relative gain > tol
    tol: float = 1e-3
    rrt_seeds: int = 2             # RRT-Connect seeds for contexts no restart solves
    rrt_time: float = 1.0          # RRT-Connect time limit (s)
    rrt_resolution: float = 0.005  # its motion-check step / space extent (14 mm in 2-D: walls are 80 mm
                                   # thick with radius and margin; the final verdict is Coal's anyway)
    rrt_sigma0: float = 0.03       # CMA-ES step size around an RRT seed
    seed_profile: float = 0.0      # RRT seed via-points at arc-length fraction (1 - a) s + a mj(s)
    distinct: float = 0.08         # optima closer than this everywhere (max pointwise) are one
    max_cost_ratio: float = 2.0    # drop optima costing more than this x the best one
    noise_max: float = 0.02        # copy noise sigma = min(noise_max, noise_fraction * clearance)
    noise_fraction: float = 0.3
    check_substeps: int = 4        # the exact check sees the spline at (H - 1) * this + 1 phases
    min_clearance: float = 0.01    # optima closer than this to an obstacle are not kept
    copy_min_clearance: float = 0.002  # noisy copies closer than this are dropped as well


SCENE_DEFAULTS: dict[str, dict] = {
    # long winding paths: more via-points; a straight line (the only restart) solves
    # neighbouring cells, RRT-Connect seeds the rest
    "maze2d": dict(n_via=14, restarts=1, max_generations=150, patience=15, rrt_seeds=3),
}


def default_config(scene_name: str, **overrides) -> ExpertConfig:
    return replace(ExpertConfig(), **{**SCENE_DEFAULTS.get(scene_name, {}), **overrides})


# ---------------------------------------------------------------------------------------
# Cost of a CMA-ES population
# ---------------------------------------------------------------------------------------

class _Field:
    """Analytic signed distance (the formula of models.scenes.signed_distance), capped:
    `field(p)` = min(sdf(p), cap) exactly, which is all a hinge active below `cap` needs.

    The hot loop of the optimiser, so it is built for few torch operations:
    - spheres and boxes are one shape, a rounded box (centre c, half size h, radius r):
      sdf = |max(|p - c| - h, 0)| + min(max_i(|p - c| - h)_i, 0) - r (a sphere has h = 0,
      a box r = 0);
    - a cell list: each point is tested only against the obstacles that can come within
      `cap` of its cell of a uniform grid (the sdf is 1-Lipschitz, so an obstacle whose
      distance from the cell centre is >= cap + half the cell diagonal cannot matter in the
      cell); the few points outside the grid are tested against all obstacles.
    """

    def __init__(self, obstacles: Sequence[Obstacle], dim: int, cap: float = math.inf,
                 lower: np.ndarray | None = None, upper: np.ndarray | None = None, pad: float = 0.25):
        self.dim, self.cap = dim, float(cap)
        rows = []
        for o in obstacles:
            if isinstance(o, Sphere):
                rows.append(list(o.center) + [0.0] * dim + [o.radius])
            elif isinstance(o, Box):
                rows.append(list(o.center) + [0.5 * s for s in o.size] + [0.0])
            else:
                raise TypeError(f"unsupported obstacle {o!r}")
        packed = np.array(rows, dtype=np.float64).reshape(-1, 2 * dim + 1)
        self.count = len(packed)
        self.grid = None
        if self.count and math.isfinite(self.cap) and lower is not None:
            cells = 40 if dim == 2 else 16
            lo = np.asarray(lower, dtype=np.float64) - pad
            hi = np.asarray(upper, dtype=np.float64) + pad
            width = (hi - lo) / cells
            axes = [lo[i] + (np.arange(cells) + 0.5) * width[i] for i in range(dim)]
            centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
            reach = self.cap + 0.5 * float(np.linalg.norm(width)) + 1e-6
            near = self._sdf_np(centres, packed) < reach                                # (C, O)
            k = max(1, int(near.sum(axis=1).max()))
            table = np.full((len(centres), k), self.count, dtype=np.int64)              # pad: dummy
            for c in np.flatnonzero(near.any(axis=1)):
                idx = np.flatnonzero(near[c])
                table[c, :len(idx)] = idx
            dummy = np.concatenate([np.full(dim, 1e3), np.zeros(dim), [0.0]])[None]   # never nearest
            self.grid = (torch.tensor(lo, dtype=torch.float32), torch.tensor(1.0 / width, dtype=torch.float32),
                         cells, torch.tensor(cells ** np.arange(dim)[::-1].copy(), dtype=torch.int64),
                         torch.tensor(table))
            packed = np.concatenate([packed, dummy])
        self.packed = torch.tensor(packed, dtype=torch.float32)

    @staticmethod
    def _sdf_np(p: np.ndarray, packed: np.ndarray) -> np.ndarray:
        """(M, d), (O, 2d+1) -> per-obstacle distances (M, O), float64."""
        d = p.shape[-1]
        q = np.abs(p[:, None, :] - packed[:, :d]) - packed[:, d:2 * d]
        return (np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0) - packed[:, 2 * d])

    def _sdf(self, p: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """p (M, d), obs (M, K, 2d+1) or (K, 2d+1) -> min over the K obstacles (M,)."""
        d = self.dim
        q = (p[:, None, :] - obs[..., :d]).abs_().sub_(obs[..., d:2 * d])
        inside = q.amax(dim=-1).clamp_(max=0.0)
        dist = q.clamp_(min=0.0).square_().sum(dim=-1).sqrt_().add_(inside).sub_(obs[..., 2 * d])
        return dist.amin(dim=-1)

    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        """(M, d) float32 -> min(sdf, cap) (M,); +inf (capped) without obstacles."""
        p = p.to(torch.float32)
        if not self.count:
            return torch.full(p.shape[:1], self.cap)
        if self.grid is None:
            return self._sdf(p, self.packed).clamp_(max=self.cap)
        lo, inv, cells, stride, table = self.grid
        ij = ((p - lo) * inv).floor_()
        out = self._sdf(p, self.packed[table[(ij.clamp(0, cells - 1).long() * stride).sum(dim=-1)]])
        if float(ij.amin()) < 0 or float(ij.amax()) >= cells:
            o = ((ij < 0) | (ij >= cells)).any(dim=-1)
            out[o] = self._sdf(p[o], self.packed[:-1])
        return out.clamp_(max=self.cap)


class _Problem:
    """One context: via-points x (P, n_via * d) -> cost (P,), and curves for checks."""

    def __init__(self, robot: Robot, obstacles: Sequence[Obstacle], start: np.ndarray, goal: np.ndarray,
                 cfg: ExpertConfig):
        self.robot, self.cfg = robot, cfg
        self.d, self.n = robot.dof, cfg.n_via
        self.start, self.goal = start, goal
        self.hinge_level = float(robot.collision_radius + max(cfg.hinge_margin, cfg.hard_margin))
        self.hard_level = float(robot.collision_radius + cfg.hard_margin)
        self.field = _Field(obstacles, robot.dof, cap=self.hinge_level, lower=robot.lower, upper=robot.upper)
        a0, _, a2 = via_point_operators(cfg.n_via, cfg.dense)
        f32 = torch.float32
        self.b0 = torch.tensor(a0[:, 1:-1], dtype=f32)
        self.b2 = torch.tensor(a2[:, 1:-1], dtype=f32)
        ends = np.stack([start, goal])
        self.c0 = torch.tensor(a0[:, [0, -1]] @ ends, dtype=f32)
        self.c2 = torch.tensor(a2[:, [0, -1]] @ ends, dtype=f32)
        self.lo = torch.tensor(robot.lower + cfg.limit_margin, dtype=f32)
        self.hi = torch.tensor(robot.upper - cfg.limit_margin, dtype=f32)

    def curve(self, x: np.ndarray) -> np.ndarray:
        """(P, n*d) -> dense curves (P, dense, d)."""
        v = torch.as_tensor(np.asarray(x, dtype=np.float32)).reshape(-1, self.n, self.d)
        return (torch.matmul(self.b0, v) + self.c0).numpy()

    def terms(self, x: np.ndarray) -> dict[str, np.ndarray]:
        with torch.no_grad():
            v = torch.as_tensor(np.asarray(x, dtype=np.float32)).reshape(-1, self.n, self.d)
            q = torch.matmul(self.b0, v) + self.c0                      # (P, L, d)
            qdd = torch.matmul(self.b2, v) + self.c2
            seg = (q[:, 1:] - q[:, :-1]).norm(dim=-1)                  # (P, L-1)
            length = seg.sum(dim=1)
            smooth = qdd.square().sum(dim=-1).mean(dim=1)
            sdf = self.field(q.reshape(-1, self.d)).reshape(q.shape[:2])
            out = (q - self.hi).clamp(min=0.0).sum(dim=-1).add_((self.lo - q).clamp(min=0.0).sum(dim=-1))
            hard = (self.hard_level - sdf).clamp_(min=0.0).add_(out)
            soft = (self.hinge_level - sdf).clamp_(min=0.0)
            # line integrals (a curve cannot lower them by speeding through an obstacle)
            w = torch.cat([seg[:, :1], seg[:, 1:] + seg[:, :-1], seg[:, -1:]], dim=1) * 0.5
            hinge = (hard * w).sum(dim=1)
            worst = hard.amax(dim=1)
            clear = (soft * w).sum(dim=1)
        return {"length": length.numpy(), "smooth": smooth.numpy(), "hinge": hinge.numpy(), "worst": worst.numpy(),
                "clearance": clear.numpy()}

    def cost(self, x: np.ndarray) -> np.ndarray:
        t = self.terms(x)
        c = self.cfg
        return (c.w_collision * t["hinge"] + c.w_worst * t["worst"] + c.w_clearance * t["clearance"]
                + c.w_length * t["length"]
                + c.w_smooth * t["smooth"]).astype(np.float64)


def _phase_profile(s: np.ndarray) -> np.ndarray:
    """Arc-length fraction at phase s of a rest-to-rest minimum-jerk motion."""
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s ** 2)


def _via_phases(n_via: int) -> np.ndarray:
    return np.arange(1, n_via + 1) / (n_via + 1)


def _initial_guesses(problem: "_Problem", cfg: ExpertConfig, rng: np.random.Generator) -> list[np.ndarray]:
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


def _cmaes(problem: _Problem, means: Sequence[np.ndarray], sigma: float, seeds: Sequence[int],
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


# ---------------------------------------------------------------------------------------
# Splines, exact checks
# ---------------------------------------------------------------------------------------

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
    from .verify import positions_within_limits

    (q,) = _spline(start, goal, via, (horizon - 1) * substeps + 1)
    dense = checker.check(q)
    coarse = checker.check(q[:, ::substeps])
    ok = dense.collision_free & coarse.collision_free & positions_within_limits(robot, q)
    clearance = np.minimum(np.asarray(dense.min_clearance, dtype=np.float64),
                           np.asarray(coarse.min_clearance, dtype=np.float64))
    return ok, clearance


# ---------------------------------------------------------------------------------------
# RRT seeds in a fresh process
# ---------------------------------------------------------------------------------------

def _rrt_isolated(robot: Robot, obstacles, start, goal, time_limit: float, seed: int,
                  resolution: float = 0.002) -> np.ndarray | None:
    """plan_rrt_connect in a forked child, so that OMPL's global RNG is seeded for this
    call alone (it ignores a seed once the process has drawn random numbers)."""
    from .baselines import ompl_rrt

    if not hasattr(os, "fork"):
        return ompl_rrt.plan_rrt_connect(robot, obstacles, start, goal, time_limit=time_limit, seed=seed,
                                         resolution=resolution)
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: plan, send the path, leave without running any exit handlers
        code = 0
        try:
            os.close(read_fd)
            path = ompl_rrt.plan_rrt_connect(robot, obstacles, start, goal, time_limit=time_limit, seed=seed,
                                             resolution=resolution)
            data = pickle.dumps(None if path is None else np.asarray(path, dtype=np.float64))
            with os.fdopen(write_fd, "wb") as fh:
                fh.write(data)
        except BaseException:  # noqa: BLE001 - the parent sees an empty answer
            code = 1
        finally:
            os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as fh:
        data = fh.read()
    os.waitpid(pid, 0)
    if not data:
        return None
    result = pickle.loads(data)  # our own child's bytes
    return None if result is None else np.asarray(result, dtype=np.float64)


# ---------------------------------------------------------------------------------------
# One context
# ---------------------------------------------------------------------------------------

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
    obstacles: tuple[dict, ...] = ()   # the context's own field (scene "random")


def _cpu_time() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _sample_free(rng, robot: Robot, field: _Field, cfg: ExpertConfig, count: int = 256) -> np.ndarray:
    lo, hi = robot.lower + cfg.context_margin, robot.upper - cfg.context_margin
    p = rng.uniform(lo, hi, size=(count, robot.dof))
    sdf = field(torch.as_tensor(p, dtype=torch.float32)).numpy().astype(np.float64)
    return p[sdf - robot.collision_radius > cfg.context_margin]


def _draw_context(rng, robot: Robot, field: _Field, cfg: ExpertConfig, attempts: int = 64):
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
                  per_context: int, horizon: int, cfg: ExpertConfig) -> ContextResult:
    """Draw context `index` of the dataset seeded `seed` and solve it. obstacles None means
    a fresh `random_scene` for this context."""
    from .verify import CollisionChecker

    t0, c0 = time.perf_counter(), _cpu_time()
    ss = np.random.SeedSequence([int(seed), int(index)])
    scene_ss, ctx_ss, cma_ss, noise_ss, rrt_ss = ss.spawn(5)
    own = ()
    if obstacles is None:
        obstacles = random_scene(robot.dof, np.random.default_rng(scene_ss)).obstacles
        own = tuple(o.to_dict() for o in obstacles)
    obstacles = tuple(obstacles)
    field = _Field(obstacles, robot.dof)
    d = robot.dof
    empty = np.zeros((0, horizon, d), dtype=np.float32)

    def result(start, goal, q=empty, qd=empty, qdd=empty, optima=0, solved_by=None, tried=0, kept=0,
               min_clear=math.inf, opt_clear=()):
        return ContextResult(index, np.asarray(start, dtype=np.float32), np.asarray(goal, dtype=np.float32),
                             q, qd, qdd, optima, solved_by, tried, kept, float(min_clear), tuple(opt_clear),
                             time.perf_counter() - t0, _cpu_time() - c0, own)

    ctx = _draw_context(np.random.default_rng(ctx_ss), robot, field, cfg)
    if ctx is None:
        nan = np.full(d, np.nan)
        return result(nan, nan)
    start, goal = ctx
    problem = _Problem(robot, obstacles, start, goal, cfg)
    checker = CollisionChecker(robot, obstacles)
    cma_seeds = cma_ss.generate_state(cfg.restarts + cfg.rrt_seeds)
    guess_rng = np.random.default_rng(cma_ss.spawn(1)[0])

    # 1-2. restarts, then RRT seeds if none is collision free
    candidates = _cmaes(problem, _initial_guesses(problem, cfg, guess_rng), cfg.sigma0,
                        cma_seeds[:cfg.restarts], cfg)
    solved_by = "cmaes"
    vias = np.stack([v for v, _ in candidates])
    ok, clear = _exact_ok(checker, robot, start, goal, vias, horizon, cfg.check_substeps)
    ok &= clear >= cfg.min_clearance
    if not ok.any() and cfg.rrt_seeds > 0:
        from .baselines.ompl_rrt import resample_path

        solved_by = "rrt"
        s_via = _via_phases(cfg.n_via)
        phases = (1.0 - cfg.seed_profile) * s_via + cfg.seed_profile * _phase_profile(s_via)
        means = []
        for k, rrt_seed in enumerate(rrt_ss.generate_state(cfg.rrt_seeds)):
            path = _rrt_isolated(robot, obstacles, start, goal, cfg.rrt_time, int(rrt_seed), cfg.rrt_resolution)
            if path is not None:
                means.append(resample_path(path, cfg.n_via, fractions=phases))
        candidates = _cmaes(problem, means, cfg.rrt_sigma0, cma_seeds[cfg.restarts:], cfg) if means else []
        if candidates:
            vias = np.stack([v for v, _ in candidates])
            ok, clear = _exact_ok(checker, robot, start, goal, vias, horizon, cfg.check_substeps)
            ok &= clear >= cfg.min_clearance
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
        sigma = min(cfg.noise_max, cfg.noise_fraction * max(float(clear[i]), 0.0))
        copies.append(vias[i] + sigma * noise_rng.normal(size=(per_context,) + vias[i].shape))
    copies = np.concatenate(copies) if copies else np.zeros((0, cfg.n_via, d))
    tried = len(copies)
    if tried:
        ok_c, clear_c = _exact_ok(checker, robot, start, goal, copies, horizon, cfg.check_substeps)
        ok_c &= clear_c >= cfg.copy_min_clearance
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


# ---------------------------------------------------------------------------------------
# The dataset
# ---------------------------------------------------------------------------------------

def _openblas_threads(count: int | None) -> int | None:
    """Set the thread count of every OpenBLAS loaded in this process (numpy's, scipy's);
    returns the previous count of the first one, None if none was found. One process per
    core must not also run BLAS thread pools: oversubscribed, the 28 x 28 eigh of each
    CMA-ES generation took 64 ms instead of 0.4 ms on this machine."""
    import ctypes
    import re

    try:
        with open("/proc/self/maps") as fh:
            libs = sorted(set(re.findall(r"(/\S+openblas\S*\.so[.\d]*)", fh.read())))
    except OSError:
        return None
    previous = None
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                     "openblas_set_num_threads"):
            setter, getter = getattr(lib, name, None), getattr(lib, name.replace("_set_", "_get_"), None)
            if setter is None:
                continue
            if getter is not None and previous is None:
                previous = int(getter())
            if count is not None:
                setter(ctypes.c_int(int(count)))
            break
    return previous


def _worker_init() -> None:
    torch.set_num_threads(1)
    _openblas_threads(1)


def _solve_task(task) -> ContextResult:
    return solve_context(*task)


def code_version() -> str:
    """`git describe --always --dirty` of the source tree, else the installed version."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=here, capture_output=True,
                             text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            return f"git:{out.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        from importlib.metadata import version

        return f"flowmp {version('flowmp')}"
    except Exception:  # noqa: BLE001 - not installed
        return "unknown"


def generate_dataset(robot: Robot | str, scene_name: str, contexts: int, per_context: int, seed: int,
                     horizon: int = 64, n_via: int | None = None, workers: int | None = None,
                     progress: bool = True, config: ExpertConfig | None = None) -> ExpertSet:
    """Expert set of `contexts` contexts in scene `scene_name` ("random": a fresh random
    obstacle field per context), `per_context` noisy copies per distinct optimum.

    n_via None: the scene's default (8; 14 for maze2d). workers None: all cores; 1 runs in
    this process. The result depends on (robot, scene, contexts, per_context, seed, horizon,
    config) only, not on workers.
    """
    if isinstance(robot, str):
        robot = get_robot(robot)
    if contexts < 0 or per_context < 1 or horizon < 2:
        raise ValueError("need contexts >= 0, per_context >= 1, horizon >= 2")
    cfg = config or default_config(scene_name)
    if n_via is not None:
        cfg = replace(cfg, n_via=int(n_via))
    if scene_name == "random":
        obstacles = None
    else:
        scene = load_scene(scene_name)
        if scene.dim != robot.dof:
            raise ValueError(f"scene {scene_name!r} is {scene.dim}-D, robot {robot.name!r} has {robot.dof} dof")
        obstacles = scene.obstacles
    workers = (os.cpu_count() or 1) if workers is None else max(1, int(workers))
    tasks = [(robot, obstacles, i, int(seed), int(per_context), int(horizon), cfg) for i in range(contexts)]

    from tqdm import tqdm
    from .baselines import ompl_rrt

    t0 = time.perf_counter()
    results: list[ContextResult] = []
    bar = tqdm(total=contexts, desc=f"experts {robot.name}/{scene_name}", disable=not progress, unit="ctx")
    solved = 0

    def collect(res: ContextResult) -> None:
        nonlocal solved
        results.append(res)
        solved += res.copies_kept > 0
        bar.update(1)
        bar.set_postfix(solved=f"{solved}/{len(results)}", traj=sum(r.copies_kept for r in results), refresh=False)

    if ompl_rrt.rng_started():
        warnings.warn("this process has already drawn OMPL random numbers, so OMPL cannot be seeded: RRT-seeded "
                      "contexts depend on that history (generate in a process that has not run OMPL)",
                      RuntimeWarning, stacklevel=2)
    if workers == 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        blas = _openblas_threads(1)
        try:
            for task in tasks:
                collect(_solve_task(task))
        finally:
            torch.set_num_threads(threads)
            if blas is not None:
                _openblas_threads(blas)
    else:
        # forked workers inherit this process's OMPL RNG state: untouched, see _rrt_isolated
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        with mp.get_context(method).Pool(min(workers, max(contexts, 1)), initializer=_worker_init) as pool:
            for res in pool.imap(_solve_task, tasks, chunksize=1):
                collect(res)
    bar.close()
    elapsed = time.perf_counter() - t0
    return _assemble(robot, scene_name, results, per_context, int(seed), horizon, cfg, elapsed, workers)


def _assemble(robot: Robot, scene_name: str, results: list[ContextResult], per_context: int, seed: int,
              horizon: int, cfg: ExpertConfig, elapsed: float, workers: int) -> ExpertSet:
    d = robot.dof
    results = sorted(results, key=lambda r: r.index)
    kept = [r for r in results if r.copies_kept > 0]

    def cat(name, shape_tail, dtype=np.float32):
        parts = [getattr(r, name) for r in kept]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,) + shape_tail, dtype=dtype)

    q, qd, qdd = (cat(n, (horizon, d)) for n in ("q", "qd", "qdd"))
    start = np.concatenate([np.repeat(r.start[None], r.copies_kept, 0) for r in kept]) if kept else np.zeros((0, d))
    goal = np.concatenate([np.repeat(r.goal[None], r.copies_kept, 0) for r in kept]) if kept else np.zeros((0, d))
    context = np.concatenate([np.full(r.copies_kept, r.index, dtype=np.int64) for r in kept]) if kept else np.zeros(0, np.int64)
    tried = sum(r.copies_tried for r in results)
    n_kept = sum(r.copies_kept for r in results)
    solved = sum(r.optima > 0 for r in results)
    by_rrt = sum(r.solved_by == "rrt" and r.optima > 0 for r in results)
    seconds = [r.seconds for r in results]
    cpu = [r.cpu_seconds for r in results]
    clear = [r.min_clearance for r in kept]
    opt_clear = [c for r in results for c in r.optimum_clearance]
    metadata = {
        "robot": robot.name,
        "scene": scene_name,
        "horizon": int(horizon),
        "seed": int(seed),
        "n_via": int(cfg.n_via),
        "contexts": len(results),
        "contexts_solved": int(solved),
        "solved_fraction": solved / len(results) if results else 0.0,
        "per_context": int(per_context),
        "counts": {
            "trajectories": int(len(q)),
            "contexts_with_trajectories": len(kept),
            "optima": int(sum(r.optima for r in results)),
            "contexts_solved_by_rrt": int(by_rrt),
            "contexts_without_context": int(sum(not np.all(np.isfinite(r.start)) for r in results)),
            "copies_tried": int(tried),
            "copies_kept": int(n_kept),
        },
        "kept_fraction": n_kept / tried if tried else 0.0,
        "noise": {"sigma": f"min({cfg.noise_max}, {cfg.noise_fraction} * optimum clearance) per via-point",
                  "noise_max": cfg.noise_max, "noise_fraction": cfg.noise_fraction},
        "clearance": {"min": float(min(clear)) if clear else None,
                      "optimum_mean": float(np.mean(opt_clear)) if opt_clear else None,
                      "optimum_min": float(np.min(opt_clear)) if opt_clear else None},
        "timing": {"seconds": round(elapsed, 3), "workers": int(workers),
                   "seconds_per_context": float(np.mean(seconds)) if seconds else None,
                   "cpu_seconds_per_context": float(np.mean(cpu)) if cpu else None},
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "code_version": code_version(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if scene_name == "random":
        metadata["context_obstacles"] = {str(r.index): list(r.obstacles) for r in results}
    return ExpertSet(q=q, qd=qd, qdd=qdd, start=start.astype(np.float32), goal=goal.astype(np.float32),
                     context=context, metadata=metadata)


def summary(expert_set: ExpertSet) -> str:
    """Human-readable counts, solved and kept fractions, mean length and clearance."""
    m = expert_set.metadata
    counts = m.get("counts", {})
    n = len(expert_set)
    length = (np.linalg.norm(np.diff(expert_set.q.astype(np.float64), axis=1), axis=-1).sum(axis=1)
              if n else np.zeros(0))
    ctx = len(np.unique(expert_set.context)) if n else 0
    clear = m.get("clearance", {})
    timing = m.get("timing", {})
    lines = [
        f"expert set {m.get('robot', '?')}/{m.get('scene', '?')}: {n} trajectories, H={expert_set.horizon if n else m.get('horizon')}, "
        f"d={expert_set.dim if n else '?'}, n_via={m.get('n_via')}, seed={m.get('seed')}",
        f"  contexts: {m.get('contexts_solved', ctx)}/{m.get('contexts', '?')} solved "
        f"({100.0 * m.get('solved_fraction', 0.0):.1f}%), {counts.get('contexts_solved_by_rrt', 0)} via RRT seeds, "
        f"{counts.get('optima', '?')} distinct optima",
        f"  noisy copies: {counts.get('copies_kept', n)}/{counts.get('copies_tried', '?')} kept "
        f"({100.0 * m.get('kept_fraction', 0.0):.1f}%)",
        f"  length: mean {length.mean():.3f}, min {length.min():.3f}, max {length.max():.3f}" if n else "  length: -",
        f"  clearance: min over kept {_fmt(clear.get('min'))}, optima mean {_fmt(clear.get('optimum_mean'))}, "
        f"min {_fmt(clear.get('optimum_min'))}",
    ]
    if timing:
        lines.append(f"  time: {timing.get('seconds')} s on {timing.get('workers')} workers; per context "
                     f"{_fmt(timing.get('seconds_per_context'))} s wall in a worker, "
                     f"{_fmt(timing.get('cpu_seconds_per_context'))} s CPU")
    if m.get("code_version"):
        lines.append(f"  code {m['code_version']}, created {m.get('created')}")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.4f}"
