"""03 - The learned field against the no-network control and OMPL's RRT-Connect, on the same
query. The field's samples and the control's bent lines go through the same finish (fit ->
polish -> time -> verify -> rank); RRT-Connect's raw path is shown as it comes, before any
smoothing or timing (the planner's fallback stage is what puts such paths through the finish).

Shows what the field buys: in the maze, straight lines bent at random and polished rarely
find the way, RRT-Connect always does but its path is jerky before smoothing.

    .venv/bin/python examples/03_compare_with_rrt_connect.py
"""
from __future__ import annotations

import sys

import numpy as np

from flowmp.models.baselines.flowmp import FlowMPSampler
from flowmp.models.baselines.interface import BaselineQuery, BentLines, run_sampler
from flowmp.models.baselines.ompl_rrt import plan_rrt_connect
from flowmp.models.registry import ModelRegistry
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene


def main() -> int:
    robot, scene = get_robot("point_mass_2d"), load_scene("maze2d")
    start, goal = np.array([-0.85, 0.85]), np.array([0.85, -0.85])
    query = BaselineQuery(robot, start, goal, scene.obstacles, batch=25, horizon=64, seed=0)
    model = ModelRegistry.from_directory(device="cpu").select(robot.name, scene.name)
    polish = 30
    for sampler in (FlowMPSampler.recommended(model, label="FlowMP (recommended)"), BentLines()):
        verified, timing = run_sampler(sampler, query, polish, length=64)
        valid = sum(t.valid for t in verified.trajectories)
        print(f"{sampler.name:24s} {valid:2d}/25 valid   sampling {timing.sampling:6.1f} ms   "
              f"total {timing.total:6.1f} ms")
    path = plan_rrt_connect(robot, scene.obstacles, start, goal, time_limit=1.0, seed=0)
    if path is None:
        print("RRT-Connect: no path within 1 s")
        return 1
    print(f"{'OMPL RRT-Connect':24s} a path of {len(path)} vertices, "
          f"{np.linalg.norm(np.diff(path, axis=0), axis=1).sum():.2f} m long (before smoothing and timing)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
