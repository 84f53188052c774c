"""Which fallback settings pay? In-process, on held-out queries that the field alone leaves
unanswered: the fallback's paths fitted at the field's density or at twice it, with field
redraws beside them or not, waiting for every RRT-Connect run or not; measured by the
queries answered, the RMS jerk of the best trajectory and the fallback stage's time. Writes
bench/fallback_study_<scene>[_extra].md.

    .venv/bin/python -m flowmp.bench.fallback_study --scene maze2d --queries 100
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flowmp.models.budget import NO_DEADLINE
from flowmp.models.collision import CollisionChecker
from flowmp.models.fallback import FallbackSettings, run_fallback
from flowmp.models.finish import Verified
from flowmp.models.planner import finish_inputs, plan_resolved
from flowmp.models.queries import sample_queries
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import FallbackMode, PlanRequest, ReturnMode
from flowmp.models.resolve import resolve_request
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene

from .service_benchmark import rms_jerk

DEFAULT = FallbackSettings()
VARIANTS = {
    "paths, 64 waypoints / 32 control points, polish 2 cm":
        replace(DEFAULT, path_horizon=64, path_control_points=32, polish_margins=(0.02,)),
    "paths, 128 / 64, polish 2 cm": replace(DEFAULT, polish_margins=(0.02,)),
    "paths, 128 / 64, polish 2 cm, 5 mm and 1 mm, and the exact polyline (default)": DEFAULT,
    "default + 3 field redraws per path (t0 0.6)": replace(DEFAULT, refine_copies=3),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="maze2d")
    parser.add_argument("--extra", action="store_true", help="with the scene's unseen extra obstacles")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", type=Path, default=None, help="default: bench/fallback_study_<scene>.md")
    args = parser.parse_args(argv)

    robot = get_robot("point_mass_2d" if args.scene.endswith("2d") else "point_mass_3d")
    scene = load_scene(args.scene)
    extra = scene.extra_obstacles if args.extra else ()
    out = args.out or Path("bench") / f"fallback_study_{scene.name}{'_extra' if extra else ''}.md"
    model = ModelRegistry.from_directory(device="cpu").select(robot.name, scene.name)
    queries = sample_queries(robot, scene.obstacles + tuple(extra), args.queries, seed=args.seed + int(args.extra))
    resolved = [resolve_request(PlanRequest(robot=robot.name, scene=scene.name, obstacles=tuple(extra),
                                            start=tuple(q.start), goal=tuple(q.goal), seed=i,
                                            fallback=FallbackMode.NEVER, return_mode=ReturnMode.BEST), model)
                for i, q in enumerate(queries)]
    hard = [r for r in tqdm(resolved, desc="field alone") if plan_resolved(r).num_valid == 0]
    lines = [f"# Fallback study: {scene.name}{' + extra obstacles' if extra else ''}", "",
             f"Command: `python -m flowmp.bench.fallback_study --scene {args.scene}{' --extra' if extra else ''} "
             f"--queries {args.queries}` (seed {args.seed}), in-process on this CPU, the shipped model "
             f"`{model.id}` with its recommended settings.", "",
             f"The field alone answers {len(queries) - len(hard)} of {len(queries)} held-out queries; the other "
             f"{len(hard)} go to the fallback stage in each variant (RRT-Connect seeded alike in both).", "",
             "| fallback variant | answered (of the field's misses) | best is a field redraw | "
             "RMS jerk of the best (m/s^3) | fallback stage p50 ms | p95 ms |", "|---|---|---|---|---|---|"]
    for label, settings in VARIANTS.items():
        answered, redraw_best, jerks, times = 0, 0, [], []
        for request in tqdm(hard, desc=label):
            request = replace(request, deadline=NO_DEADLINE)
            started = time.perf_counter()
            outcome = run_fallback(request, finish_inputs(request, CollisionChecker(robot, request.obstacles)), 1,
                                   settings)
            times.append((time.perf_counter() - started) * 1e3)
            if not outcome.verified:
                continue
            merged = Verified.merged(outcome.verified)
            redrawn = np.concatenate(outcome.redrawn)
            best = int(merged.order[0])
            if merged.trajectories[best].valid:
                answered += 1
                redraw_best += bool(redrawn[best])
                jerks.append(rms_jerk(merged.trajectories[best].t, merged.trajectories[best].qdd))
        pct = lambda x: f"{np.percentile(times, x):.0f}" if times else "-"
        lines.append(f"| {label} | {answered}/{len(hard)} | {redraw_best} | "
                     f"{np.mean(jerks) if jerks else float('nan'):.2f} | {pct(50)} | {pct(95)} |")
    out.write_text("\n".join(lines) + "\n")
    print(out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
