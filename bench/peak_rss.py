"""Peak resident memory of the largest plan request the service's default cost bound allows
(ARCHITECTURE.md §7, "Bounded work"): 256 trajectories x RK4-30 (sampling 256 x 120 x 64 =
1.97 M of FLOWMP_MAX_SAMPLING_COST 2 M), 122 polish iterations (3.99 M of FLOWMP_MAX_POLISH_COST
4 M), length 1024, the wire's 512 request obstacles on top of the scene's, return "all", and the
answer's JSON. Each case runs in a fresh process (ru_maxrss is a high-water mark): its model
loaded and warmed up with a small plan first, then the large one.

    python -m flowmp.bench.peak_rss [--out bench/PEAK_RSS.md] [--panda]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = {  # name -> (robot, scene, model source, obstacle kinds)
    "point_mass_2d maze2d, 512 spheres": ("point_mass_2d", "maze2d", "shipped", "sphere"),
    "point_mass_2d maze2d, 256 spheres + 256 boxes": ("point_mass_2d", "maze2d", "shipped", "mixed"),
}
# --panda: the guidance alone is 16,384 configurations x 75 spheres x 512 obstacles per network
# evaluation, hours on a CPU without a deadline (the service's stops it); for a GPU machine
PANDA_CASE = {"panda (tiny random network), 512 spheres": ("panda", None, "tiny_panda", "sphere")}
CASES_ALL = {**CASES, **PANDA_CASE}
LARGEST = {"num_trajectories": 256, "steps": 30, "solver": "rk4", "polish_iterations": 122, "length": 1024,
           "return": "all", "fallback": "never", "seed": 0}


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _obstacles(robot, start, goal, kind: str, count: int = 512, seed: int = 0) -> list[dict]:
    """Small obstacles scattered over the workspace, none touching the start or the goal
    (by the robot's own exact checker)."""
    import numpy as np

    from flowmp.models.scenes import Box, Sphere
    from flowmp.models.worlds import collision_checker

    rng = np.random.default_rng(seed)
    dim = robot.dof if robot.is_point else 3
    low, high = (robot.lower, robot.upper) if robot.is_point else (np.array([-0.8, -0.8, 0.0]), np.array([0.8, 0.8, 1.2]))
    ends = np.array([start, goal], dtype=float)
    out: list[dict] = []
    while len(out) < count:
        center = rng.uniform(low, high).tolist()
        if kind == "mixed" and len(out) % 2 == 1:
            wire, obstacle = {"type": "box", "center": center, "size": [0.03] * dim}, Box(tuple(center), (0.03,) * dim)
        else:
            radius = float(rng.uniform(0.005, 0.02))
            wire, obstacle = {"type": "sphere", "center": center, "radius": radius}, Sphere(tuple(center), radius)
        if not collision_checker(robot, (obstacle,)).points_in_collision(ends).any():
            out.append(wire)
    return out


def run_case(name: str) -> dict:
    """In this process: load, warm up, plan the largest request, write its JSON; the RSS figures."""
    import torch

    torch.set_num_threads(1)
    from flowmp.models.planner import plan
    from flowmp.models.registry import ModelRegistry
    from flowmp.models.robots import get_robot
    from flowmp.service.schemas import PlanRequestIn, plan_payload, to_plan_request

    robot_name, scene, source, kind = CASES_ALL[name]
    robot = get_robot(robot_name)
    if source == "shipped":
        registry = ModelRegistry.from_directory(None, "cpu")
    else:  # no Panda checkpoint ships yet: the test suite's random network walks the same pipeline
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # a source checkout: tests/ beside bench/
        from tests.conftest import write_tiny_panda_checkpoint

        directory = Path(tempfile.mkdtemp())
        write_tiny_panda_checkpoint(directory)
        registry = ModelRegistry.from_directory(directory, "cpu")
    span = robot.upper - robot.lower
    start, goal = (robot.lower + 0.1 * span).tolist(), (robot.upper - 0.1 * span).tolist()
    if robot.is_point:
        start, goal = [-0.95, -0.95], [0.95, 0.95]
    base = {"robot": robot_name, "start": start, "goal": goal, **({"scene": scene} if scene else {})}

    def run(body: dict) -> tuple[str, float, int]:
        request = to_plan_request(PlanRequestIn.model_validate_json(json.dumps(body)))
        model = registry.select(request.robot, request.scene, request.model)
        started = time.perf_counter()
        result = plan(model, request)
        payload = plan_payload(result, "peak-rss")
        return result.status.value, time.perf_counter() - started, len(payload)

    run({**base, "num_trajectories": 2, "length": 64, "polish_iterations": 2, "fallback": "never", "seed": 0})
    baseline = _rss_mb()
    obstacles = _obstacles(robot, start, goal, kind)
    status, seconds, size = run({**base, **LARGEST, "obstacles": obstacles})
    peak = _rss_mb()
    scene_obstacles = 0
    if scene:
        from flowmp.models.scenes import load_scene

        scene_obstacles = len(load_scene(scene).obstacles)
    return {"case": name, "status": status, "seconds": round(seconds, 1), "answer_mb": round(size / 2**20, 1),
            "baseline_mb": round(baseline), "peak_mb": round(peak), "growth_mb": round(peak - baseline),
            "obstacles": len(obstacles) + scene_obstacles}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/PEAK_RSS.md")
    parser.add_argument("--panda", action="store_true", help="also the Panda (a random network; slow on a CPU)")
    parser.add_argument("--case", default=None, help=argparse.SUPPRESS)  # one case, in a child process
    args = parser.parse_args(argv)
    if args.case is not None:
        print(json.dumps(run_case(args.case)))
        return 0
    rows = []
    for name in (CASES_ALL if args.panda else CASES):
        child = subprocess.run([sys.executable, "-m", "flowmp.bench.peak_rss", "--case", name], capture_output=True,
                               text=True, check=True)
        rows.append(json.loads(child.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
        write_report(rows, Path(args.out))  # after every case: a long run keeps what it measured
    print(f"wrote {args.out}")
    return 0


def write_report(rows: list[dict], out: Path) -> None:
    lines = ["# Peak memory of the largest request the cost bound allows", "",
             "`python -m flowmp.bench.peak_rss` (each case in a fresh process, one torch thread, CPU; a shared, "
             "loaded 2-core machine). The request: " + ", ".join(f"`{k}` {v}" for k, v in LARGEST.items()) +
             ", 512 request obstacles on top of the scene's; the answer's JSON written too. "
             "Baseline: after loading the model and one small warm-up plan.", "",
             "| case | obstacles | status | plan + JSON s | answer MB | baseline RSS MB | peak RSS MB | growth MB |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['obstacles']} | {r['status']} | {r['seconds']} | {r['answer_mb']} | "
              f"{r['baseline_mb']} | {r['peak_mb']} | {r['growth_mb']} |" for r in rows]
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
