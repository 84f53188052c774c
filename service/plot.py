"""The figure of `flowmp plan --plot`: one plan answer drawn from its wire JSON (so a running
server's answer and an in-process one look the same).

Left, the scene from above: obstacles (the scene's and the request's), every returned
trajectory (valid thin blue, rejected dashed, coloured by the first reason, the best thick
green); point robots in their own coordinates, the Panda as its hand's path. Right, the best
trajectory's q, qd and qdd against time with their limits: in the robot's units when every
axis shares a limit, else as fractions of each axis's limit.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

REJECTED_COLOURS = {"collision": "tab:red", "limits": "tab:orange", "workspace": "tab:purple", "endpoints": "tab:brown"}


def request_limits(robot: Mapping[str, Any], request: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The request's velocity / acceleration limits per axis (as models.resolve reads them)."""
    limits = request.get("limits") or {}
    scales = {"velocity": request.get("max_velocity_scaling_factor") or limits.get("velocity_scale", 1.0),
              "acceleration": request.get("max_acceleration_scaling_factor") or limits.get("acceleration_scale", 1.0)}
    out = {}
    for key, scale in scales.items():
        explicit = limits.get(f"max_{key}")
        out[key] = np.asarray(explicit if explicit is not None else np.asarray(robot["default_limits"][key]) * scale,
                              dtype=float)
    return out


def _hand_path(q: np.ndarray) -> np.ndarray:
    from flowmp.models.panda_ik import hand_poses  # Pinocchio: only for the arm

    return hand_poses(q)[0]


def _footprint(ax, obstacle: Mapping[str, Any]) -> None:
    """An obstacle seen from above (x, y): a circle, or its box's outline (axis-aligned boxes
    exactly, oriented ones and cylinders by the box around them)."""
    import matplotlib.patches as patches

    from flowmp.models.oriented import aabb_half_extents, quaternion_matrix

    center = np.asarray(obstacle["center"], dtype=float)
    style = {"color": "0.6", "lw": 0}
    if obstacle["type"] == "sphere":
        ax.add_patch(patches.Circle(center[:2], obstacle["radius"], **style))
        return
    if obstacle["type"] == "box":
        half = 0.5 * np.asarray(obstacle["size"], dtype=float)
    else:
        half = np.array([obstacle["radius"], obstacle["radius"], 0.5 * obstacle["length"]])
    if obstacle.get("orientation") is not None:
        half = np.asarray(aabb_half_extents(quaternion_matrix(tuple(obstacle["orientation"])), tuple(half)))
    ax.add_patch(patches.Rectangle(center[:2] - half[:2], 2 * half[0], 2 * half[1], **style))


def _draw_scene(ax, answer: Mapping[str, Any], obstacles: Sequence[Mapping[str, Any]], robot: Mapping[str, Any]):
    arm = robot["collision"]["kind"] != "sphere"
    for o in obstacles:
        _footprint(ax, o)
    trajectories = answer["trajectories"]
    best = answer.get("best")
    labelled = set()
    for i, t in enumerate(trajectories):
        q = np.asarray(t["q"], dtype=float)
        xy = _hand_path(q) if arm else q
        if t["valid"]:
            label = None if "valid" in labelled else "valid"
            labelled.add("valid")
            ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", lw=0.8, alpha=0.6, label=label)
        else:
            reason = (t.get("rejected_by") or ["collision"])[0]
            label = None if reason in labelled else f"rejected: {reason}"
            labelled.add(reason)
            ax.plot(xy[:, 0], xy[:, 1], color=REJECTED_COLOURS.get(reason, "0.3"), lw=0.8, ls="--", alpha=0.7,
                    label=label)
    if best is not None:
        xy = np.asarray(trajectories[best]["q"], dtype=float)
        xy = _hand_path(xy) if arm else xy
        ax.plot(xy[:, 0], xy[:, 1], color="tab:green", lw=2.6, label="best")
        ax.plot(*xy[0, :2], "o", color="k", ms=6)
        ax.plot(*xy[-1, :2], "*", color="k", ms=11)
    if arm:
        ax.set_title("hand path, top view (x, y in m)")
        ax.set_xlim(-1.0, 1.0)
        ax.set_ylim(-1.0, 1.0)
    else:
        lower, upper = robot["position_bounds"]["lower"], robot["position_bounds"]["upper"]
        ax.set_xlim(lower[0], upper[0])
        ax.set_ylim(lower[1], upper[1])
        ax.set_title("scene" + (" (x, y of 3-D)" if robot["dof"] == 3 else ""))
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=7, framealpha=0.8)


def _profile(ax, t: np.ndarray, values: np.ndarray, limit: np.ndarray | None, names: Sequence[str], ylabel: str):
    shared = limit is not None and np.allclose(limit, limit[0])
    scaled = values if limit is None or shared else values / limit
    for k, name in enumerate(names):
        ax.plot(t, scaled[:, k], lw=1.2, label=name)
    if limit is not None:
        bound = float(limit[0]) if shared else 1.0
        for sign in (1, -1):
            ax.axhline(sign * bound, color="k", ls=":", lw=1)
        ylabel = ylabel if shared else f"{ylabel} / limit"
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def plot_plan(answer: Mapping[str, Any], request: Mapping[str, Any], obstacles: Sequence[Mapping[str, Any]],
              robot: Mapping[str, Any], path: Path) -> Path:
    """Write the figure of `answer` (POST /plan's JSON) for `request` to `path` (PNG).
    `obstacles`: the scene's and the request's (wire dicts); `robot`: its GET /robots entry."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 6), layout="constrained")
    grid = fig.add_gridspec(3, 2, width_ratios=(1.1, 1))
    _draw_scene(fig.add_subplot(grid[:, 0]), answer, obstacles, robot)
    axes = [fig.add_subplot(grid[i, 1]) for i in range(3)]
    units = robot.get("units", {})
    best = answer.get("best")
    where = f" in {request['scene']}" if request.get("scene") else ""
    fig.suptitle(f"{request.get('robot')}{where}: {answer['status']}, "
                 f"{answer['num_valid']} of {answer['num_sampled']} returned valid ({answer['model']['id']})")
    if best is None:
        for ax in axes:
            ax.text(0.5, 0.5, "no valid trajectory", ha="center", va="center", transform=ax.transAxes)
    else:
        traj = answer["trajectories"][best]
        t = np.asarray(traj["t"], dtype=float)
        names = traj.get("joint_names") or [f"axis {k}" for k in range(robot["dof"])]
        limits = request_limits(robot, request)
        bounds = robot["position_bounds"]
        lower, upper = np.asarray(bounds["lower"], float), np.asarray(bounds["upper"], float)
        q = np.asarray(traj["q"], dtype=float)
        if np.allclose(lower, lower[0]) and np.allclose(upper, upper[0]):
            _profile(axes[0], t, q, None, names, f"q [{units.get('position', '')}]")
            for bound in (lower[0], upper[0]):
                axes[0].axhline(bound, color="k", ls=":", lw=1)
        else:  # each joint's place between its bounds, 0 .. 1
            _profile(axes[0], t, (q - lower) / (upper - lower), None, names, "q, 0 = lower .. 1 = upper")
            for bound in (0.0, 1.0):
                axes[0].axhline(bound, color="k", ls=":", lw=1)
        _profile(axes[1], t, np.asarray(traj["qd"], float), limits["velocity"], names,
                 f"qd [{units.get('velocity', '')}]")
        _profile(axes[2], t, np.asarray(traj["qdd"], float), limits["acceleration"], names,
                 f"qdd [{units.get('acceleration', '')}]")
        axes[0].set_title(f"best: {traj['duration']:.2f} s, limit ratio {traj['limit_ratio'] or float('nan'):.2f}")
        axes[0].legend(loc="upper right", fontsize=7, ncol=min(len(names), 4))
    axes[2].set_xlabel("t [s]")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
