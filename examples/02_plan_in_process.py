"""02 - Plan in the process, with no server: the same pipeline the service runs.

Loads the shipped checkpoints, picks the one for (robot, scene), plans one query with an
extra obstacle the model never saw, and prints every trajectory's source and verdict (with
`"return": "all"`, the rejected ones too, with the checks they failed).

    .venv/bin/python examples/02_plan_in_process.py
"""
from __future__ import annotations

import sys

from flowmp.models.planner import plan
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import PlanRequest, ReturnMode
from flowmp.models.scenes import Sphere


def main() -> int:
    registry = ModelRegistry.from_directory(device="cpu")  # the shipped checkpoints
    model = registry.select("point_mass_2d", scene="dense2d")
    request = PlanRequest(robot="point_mass_2d", scene="dense2d", start=(-0.7, 0.9), goal=(0.8, -0.85),
                          obstacles=(Sphere(center=(0.1, 0.1), radius=0.08),), num_trajectories=16, seed=1,
                          return_mode=ReturnMode.ALL)
    result = plan(model, request)
    print(f"{result.status.value} with {model.id}: {result.num_valid}/{result.num_sampled} valid")
    for rank, trajectory in enumerate(result.trajectories):
        verdict = "valid" if trajectory.valid else "rejected by " + ", ".join(r.value for r in trajectory.rejected_by)
        print(f"  #{rank:2d} {trajectory.source.value:8s} {trajectory.duration:5.2f} s  cost {trajectory.cost:8.2f}  "
              f"clearance {trajectory.min_clearance:+.3f} m  {verdict}")
    return 0 if result.num_valid else 1


if __name__ == "__main__":
    sys.exit(main())
