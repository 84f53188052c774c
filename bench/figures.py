"""Figures for the benchmark (the paper's Fig. 2 and 3 for our model): guided samples at
several flow times from t = 0 to 1 in a 2-D scene, and the velocity and acceleration
profiles of the final, timed trajectories."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from flowmp.models.card import UNCALIBRATED
from flowmp.models.field.checkpoint import LoadedModel
from flowmp.models.planner import plan
from flowmp.models.requests import FallbackMode, GuidanceWeights, PlanRequest, ReturnMode, Solver
from flowmp.models.sampler import sample_flow
from flowmp.models.robots import get_robot
from flowmp.models.scenes import Box, Scene, Sphere


def _draw_scene(ax, scene: Scene):
    import matplotlib.patches as patches

    for o in scene.obstacles:
        if isinstance(o, Sphere):
            ax.add_patch(patches.Circle(o.center, o.radius, color="0.55"))
        elif isinstance(o, Box):
            ax.add_patch(patches.Rectangle(np.subtract(o.center, np.divide(o.size, 2)), *o.size, color="0.55"))
    ax.set_xlim(scene.low[0], scene.high[0])
    ax.set_ylim(scene.low[1], scene.high[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def flow_snapshots(model: LoadedModel, scene: Scene, start, goal, batch: int = 25, steps: int = UNCALIBRATED.steps,
                   solver: Solver = UNCALIBRATED.solver, weights: GuidanceWeights = UNCALIBRATED.guidance,
                   seed: int = 0, times=(0.0, 0.25, 0.5, 0.75, 1.0)) -> dict[float, np.ndarray]:
    """Positions (B, H, 2) of the guided samples at the requested flow times (the nearest
    step of the same sampler the service runs), at the paper's setting unless told otherwise."""
    flow = sample_flow(model, np.asarray(start, dtype=float), np.asarray(goal, dtype=float), batch, scene.tensors(),
                       get_robot(model.robot).collision_radius, weights, steps, solver,
                       torch.Generator().manual_seed(seed), keep_states=True)
    by_time = dict(flow.positions_by_time)
    return {w: by_time[min(by_time, key=lambda t: abs(t - w))] for w in times}


def plot_flow(model: LoadedModel, scene: Scene, start, goal, path: Path, seed: int = 0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    snaps = flow_snapshots(model, scene, start, goal, seed=seed)
    result = plan(model, PlanRequest(robot=model.robot, start=tuple(start), goal=tuple(goal), scene=scene.name,
                                     seed=seed, return_mode=ReturnMode.ALL, fallback=FallbackMode.NEVER))
    fig = plt.figure(figsize=(3.2 * (len(snaps) + 1), 6.4))
    for i, (t, q) in enumerate(sorted(snaps.items())):
        ax = fig.add_subplot(2, len(snaps) + 1, i + 1)
        _draw_scene(ax, scene)
        ax.plot(q[:, :, 0].T, q[:, :, 1].T, lw=0.7, alpha=0.7)
        ax.set_title(f"flow time t = {t:.2f}")
    ax = fig.add_subplot(2, len(snaps) + 1, len(snaps) + 1)
    _draw_scene(ax, scene)
    for tr in result.trajectories:
        ax.plot(tr.q[:, 0], tr.q[:, 1], lw=1.0, color="tab:green" if tr.valid else "tab:red", alpha=0.8)
    ax.plot(*start, "ko")
    ax.plot(*goal, "k*", ms=10)
    ax.set_title(f"final: {result.num_valid}/{result.num_sampled} valid")
    valid = [tr for tr in result.trajectories if tr.valid][:5]
    for j, (key, label) in enumerate((("qd", "velocity (m/s)"), ("qdd", "acceleration (m/s^2)"))):
        ax = fig.add_subplot(2, 2, 3 + j)
        for tr in valid:
            values = getattr(tr, key)
            ax.plot(tr.t, values[:, 0], lw=1.0)
            ax.plot(tr.t, values[:, 1], lw=1.0, ls="--")
        ax.set_xlabel("time (s)")
        ax.set_title(f"{label}: x solid, y dashed (5 valid samples)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
