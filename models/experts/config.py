"""Parameters of the expert generator and their per-scene defaults."""
from __future__ import annotations

from dataclasses import dataclass, replace

__all__ = ["ExpertConfig", "SCENE_DEFAULTS", "ROBOT_DEFAULTS", "default_config"]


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


# An arm plans in joint space (rad) while its clearances stay in metres (ARCHITECTURE.md §2).
ROBOT_DEFAULTS: dict[str, dict] = {
    "panda": dict(
        n_via=6,                   # 42 CMA-ES dimensions; picking motions need few bends in joint space
        dense=64,                  # configurations per curve in the cost (each: 70 spheres)
        limit_margin=0.02,         # rad
        w_smooth=2e-3,             # |Q''|^2 grows with the square of a joint-space motion of 3-5 rad
        bend=(0.05, 0.35),         # x the joint-space distance (rad)
        sigma0=0.3,                # rad
        max_generations=150,
        rrt_time=2.0,
        rrt_resolution=0.001,      # x the joint space's extent (13 rad): 0.013 rad, <= 2.5 cm of any point
        rrt_sigma0=0.05,           # rad
        distinct=0.25,             # rad, max pointwise
        noise_max=0.03,            # rad
        noise_fraction=1.0,        # rad per metre of clearance margin (1 rad moves the arm's points ~1-2 m)
    ),
}


def default_config(scene_name: str, robot: str | None = None, **overrides) -> ExpertConfig:
    """The robot's defaults, then the scene's, then `overrides`."""
    return replace(ExpertConfig(), **{**ROBOT_DEFAULTS.get(robot or "", {}), **SCENE_DEFAULTS.get(scene_name, {}),
                                      **overrides})

