"""The arm's Coal sub-steps on the planner's own trajectories: the joint reach's everywhere against
the thinned ones (models/panda_collision.py, `PandaCollisionChecker.substeps`: the sharper bound of
models/panda_travel.py on segments the covering spheres prove clear of every object).

Plans held-out benchmark queries in process (field alone, every trajectory returned), then checks
each answer's 25 trajectories both ways, interleaved, and re-checks every valid one at the
midpoints between the joint reach's sub-steps: points that neither way checks on a segment near
an object, so a contact found there is one that 1 cm checks miss.

    python -m flowmp.bench.panda_substeps --queries 30 --scenes table_top shelf cage
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
from tqdm import tqdm

from flowmp.bench.panda_recheck import PandaRecheck
from flowmp.models.panda_collision import CHECK_STEP
from flowmp.models.panda_queries import BENCHMARK_SEEDS, panda_queries
from flowmp.models.panda_world import PandaChecker
from flowmp.models.planner import plan
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import FallbackMode, GoalPose, PlanRequest, ReturnMode
from flowmp.models.robots import get_robot

POSE_TOLERANCE = (0.005, 0.02)


def midpoints(recheck: PandaRecheck, q: np.ndarray) -> np.ndarray:
    """Halfway between the joint reach's sub-steps of each segment of q (L, 7)."""
    out = []
    for a, b in zip(q[:-1], q[1:]):
        n = max(1, math.ceil(float(np.abs(b - a) @ recheck.reach) / CHECK_STEP))
        out.append(a + (np.arange(1, n + 1)[:, None] - 0.5) / n * (b - a))
    return np.concatenate(out)


def run(scene: str, count: int) -> dict:
    robot = get_robot("panda")
    queries = panda_queries(scene, count, BENCHMARK_SEEDS, False)
    model = ModelRegistry.from_directory().select("panda", queries[0].scene)
    ms = {"joint reach": [], "thinned": []}
    configs = {"joint reach": 0, "thinned": 0}
    differ = valid = grazing = 0
    for i, q in enumerate(tqdm(queries, desc=f"panda {scene}", leave=False)):
        request = PlanRequest(robot="panda", start=tuple(q.start), scene=q.scene, obstacles=tuple(q.request_obstacles),
                              goal_pose=GoalPose(tuple(q.goal_position), tuple(q.goal_orientation), *POSE_TOLERANCE),
                              seed=i, fallback=FallbackMode.NEVER, return_mode=ReturnMode.ALL)
        answer = plan(model, request)
        if not answer.trajectories:
            continue
        paths = np.stack([np.asarray(t.q, dtype=np.float64) for t in answer.trajectories])
        checker = PandaChecker(robot, q.all_obstacles)
        clearance = checker.clearance(paths)
        verdicts = {}
        for way in (("joint reach", "thinned") if i % 2 == 0 else ("thinned", "joint reach")):
            started = time.perf_counter()
            report = checker.exact.check(paths, clearance if way == "thinned" else None)
            ms[way].append((time.perf_counter() - started) * 1e3)
            configs[way] += int(report.checked.sum())
            verdicts[way] = report.collision_free
        differ += int((verdicts["joint reach"] != verdicts["thinned"]).sum())
        recheck = PandaRecheck(q.all_obstacles)
        for trajectory in answer.trajectories:
            if trajectory.valid:
                valid += 1
                grazing += any(recheck.collides(c) for c in midpoints(recheck, np.asarray(trajectory.q, dtype=np.float64)))
    return dict(scene=scene, answers=len(ms["thinned"]), ms=ms, configs=configs, differ=differ, valid=valid, grazing=grazing)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--scenes", nargs="+", default=["table_top", "shelf", "cage", "spheres"])
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    print("| scene | answers | Coal ms, joint reach -> thinned (mean) | configurations checked | verdicts that differ "
          "| valid | touching at the midpoints |")
    print("|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        r = run(scene, args.queries)
        mean = {k: float(np.mean(v)) if v else float("nan") for k, v in r["ms"].items()}
        print(f"| {scene} | {r['answers']} | {mean['joint reach']:.0f} -> {mean['thinned']:.0f} | "
              f"{r['configs']['joint reach']:,} -> {r['configs']['thinned']:,} | {r['differ']} | {r['valid']} | "
              f"{r['grazing']} |", flush=True)


if __name__ == "__main__":
    main()
