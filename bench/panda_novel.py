"""The Panda in MoveIt-style scenes of kinds no model was trained on: a bin on a table, a wall with
a window, tilted solids (an oriented board and a lying cylinder) over a table, and a low board
over a table (a ceiling). The shipped families (table top, shelf, cage, sphere fields) are what
panda-random learned from; these probe how far it carries, and how often the fallback must.

Each scene is randomised by its seed (positions, sizes, angles); each query is a random
collision-free start in the joint limits and a pose goal for the hand (pointing down with a
random yaw, or through the window), drawn again until IK with 1024 seeds finds a collision-free
solution, so NO_IK_SOLUTION counts the service's IK missing one that exists (such goals can be
rare ones: among the tilted solids, some have a free solution for fewer than 1 in 1000 seeds; the
service's IK tries up to 1344 random seeds: models.planner.ik_goals). Planned in-process
with the registry's choice for a request without a scene (panda-random), `fallback: auto`, a 10 s
deadline; every returned valid trajectory is re-checked by Pinocchio + Coal directly
(bench/panda_recheck.py).

    python -m flowmp.bench.panda_novel [--queries 8] [--seed 1] [--scenes ...] [--out bench/PANDA_NOVEL.md]
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from flowmp.models.oriented import Cylinder
from flowmp.models.panda import panda_model
from flowmp.models.panda_collision import PandaCollisionChecker, world_objects
from flowmp.models.panda_ik import solve_ik
from flowmp.models.planner import plan
from flowmp.models.registry import ModelRegistry
from flowmp.models.requests import FallbackMode, GoalPose, PlanRequest, ReturnMode, Source
from flowmp.models.scenes import Box, Obstacle, Sphere

from .panda_recheck import PandaRecheck
from .service_benchmark import machine_description

__all__ = ["NovelQuery", "SCENES", "novel_queries", "main"]

TOLERANCE = (0.005, 0.02)  # m, rad: the Panda benchmark's pose tolerance
FEASIBLE_SEEDS = 1024      # IK seeds that decide a goal is reachable collision-free
GOAL_TRIES = 20


@dataclass(frozen=True)
class NovelQuery:
    scene: str
    seed: int
    obstacles: tuple[Obstacle, ...]
    start: np.ndarray
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]   # [x, y, z, w]
    solution: np.ndarray                             # (7,) the free IK solution that made the goal feasible


def _down(rng: np.random.Generator) -> tuple[float, ...]:
    """The hand pointing down (its z along -z), turned by a random yaw."""
    return tuple(Rotation.from_euler("zx", [rng.uniform(-math.pi / 2, math.pi / 2), math.pi]).as_quat())


def _table(rng: np.random.Generator) -> Box:
    return Box((rng.uniform(0.5, 0.6), rng.uniform(-0.05, 0.05), 0.18), (0.6, 1.0, 0.04))


def _bin(rng: np.random.Generator):
    cx, cy, sx, sy, t = rng.uniform(0.45, 0.55), rng.uniform(-0.15, 0.15), rng.uniform(0.28, 0.34), rng.uniform(0.28, 0.34), 0.01
    walls = [Box((cx - sx / 2, cy, 0.3), (t, sy, 0.2)), Box((cx + sx / 2, cy, 0.3), (t, sy, 0.2)),
             Box((cx, cy - sy / 2, 0.3), (sx, t, 0.2)), Box((cx, cy + sy / 2, 0.3), (sx, t, 0.2))]
    goal = lambda: ((cx + rng.uniform(-0.03, 0.03), cy + rng.uniform(-0.03, 0.03), rng.uniform(0.34, 0.4)), _down(rng))
    return [_table(rng), *walls], goal


def _window(rng: np.random.Generator):
    x, wy, wz, half = rng.uniform(0.4, 0.48), rng.uniform(-0.1, 0.1), rng.uniform(0.42, 0.55), rng.uniform(0.15, 0.18)
    t = 0.02
    wall = [Box((x, 0.0, (wz - half) / 2), (t, 1.2, wz - half)), Box((x, 0.0, (wz + half + 1.0) / 2), (t, 1.2, 1.0 - wz - half)),
            Box((x, (wy - half - 0.6) / 2, wz), (t, wy - half + 0.6, 2 * half)),
            Box((x, (wy + half + 0.6) / 2, wz), (t, 0.6 - wy - half, 2 * half))]
    # the hand's z along +x (through the window), rolled about it
    goal = lambda: ((x + rng.uniform(0.14, 0.2), wy + rng.uniform(-0.03, 0.03), wz + rng.uniform(-0.03, 0.03)),
                    tuple(Rotation.from_euler("zy", [rng.uniform(-math.pi, math.pi), math.pi / 2]).as_quat()))
    return wall, goal


def _tilted(rng: np.random.Generator):
    side = rng.choice([-1.0, 1.0])
    board = Box((0.42, side * 0.25, 0.42), (0.3, 0.02, 0.36),
                tuple(Rotation.from_euler("zx", [rng.uniform(0.25, 0.8), rng.uniform(-0.25, 0.25)]).as_quat()))
    log = Cylinder((0.45, -side * 0.2, rng.uniform(0.45, 0.55)), rng.uniform(0.04, 0.06), 0.5,
                   tuple(Rotation.from_euler("xz", [math.pi / 2, rng.uniform(-0.4, 0.4)]).as_quat()))
    goal = lambda: ((rng.uniform(0.45, 0.6), rng.uniform(-0.08, 0.08), rng.uniform(0.32, 0.4)), _down(rng))
    return [_table(rng), board, log], goal


def _ceiling(rng: np.random.Generator):
    z = rng.uniform(0.6, 0.68)
    board = Box((0.5, 0.0, z), (0.5, 1.0, 0.02))
    ball = Sphere((rng.uniform(0.4, 0.55), rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.3), 0.26), 0.06)
    goal = lambda: ((rng.uniform(0.45, 0.6), rng.uniform(-0.1, 0.1), rng.uniform(0.33, 0.42)), _down(rng))
    return [_table(rng), board, ball], goal


SCENES: dict[str, Callable] = {"bin": _bin, "window": _window, "tilted": _tilted, "ceiling": _ceiling}


def novel_queries(scene: str, count: int, seed: int, feasible_seeds: int = FEASIBLE_SEEDS) -> list[NovelQuery | None]:
    """`count` queries of one scene kind, each in its own randomised scene (seeded); None for a
    scene where no free start (1000 draws) or no feasible goal (GOAL_TRIES draws) was found."""
    panda = panda_model()
    out: list[NovelQuery | None] = []
    for k in range(count):
        rng = np.random.default_rng((seed, k, list(SCENES).index(scene)))
        obstacles, goal = SCENES[scene](rng)
        checker = PandaCollisionChecker(world_objects(obstacles))
        starts = rng.uniform(panda.lower, panda.upper, size=(1000, panda.dof))
        free = np.flatnonzero(~checker.configurations_in_collision(starts))
        query = None
        for _ in range(GOAL_TRIES if len(free) else 0):
            position, orientation = goal()
            ik = solve_ik(position, orientation, rng=rng, random_seeds=feasible_seeds, checker=checker,
                          position_tolerance=TOLERANCE[0], orientation_tolerance=TOLERANCE[1])
            if ik.found:
                query = NovelQuery(scene, k, tuple(obstacles), starts[free[0]], tuple(map(float, position)),
                                   tuple(map(float, orientation)), ik.solutions[0])
                break
        out.append(query)
    return out


def _row(scene: str, rows: list[dict], dropped: int) -> str:
    n = len(rows)
    ms = np.array([r["ms"] for r in rows])
    count = lambda key, value=True: sum(r[key] == value for r in rows)
    share = lambda k: f"{k / n:.0%}" if n else "n/a"
    others = n - sum(count("status", s) for s in ("SUCCESS", "NO_IK_SOLUTION", "NO_VALID_TRAJECTORY"))
    times = f"{np.median(ms):.0f} | {ms.max():.0f}" if n else "n/a | n/a"
    return (f"| {scene} | {n} | {dropped} | {share(count('status', 'SUCCESS'))} | {share(count('field'))} | "
            f"{share(count('fallback'))} | {count('status', 'NO_IK_SOLUTION')} | {count('status', 'NO_VALID_TRAJECTORY')} | "
            f"{others} | {times} | {sum(r['rejected'] for r in rows)} of {sum(r['checked'] for r in rows)} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--queries", type=int, default=8, help="per scene kind")
    parser.add_argument("--seed", type=int, default=1, help="1: held out (seed 0 showed the IK miss that models.planner.ik_goals fixed)")
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "PANDA_NOVEL.md")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    model = ModelRegistry.from_directory(device="cpu").select("panda", None)
    lines = []
    for scene in args.scenes:
        rows, queries = [], novel_queries(scene, args.queries, args.seed)
        for i, q in enumerate(q for q in queries if q is not None):
            request = PlanRequest(robot="panda", start=tuple(q.start), obstacles=q.obstacles, seed=i, timeout_s=10.0,
                                  goal_pose=GoalPose(q.position, q.orientation, *TOLERANCE),
                                  fallback=FallbackMode.AUTO, return_mode=ReturnMode.VALID)
            t = time.perf_counter()
            result = plan(model, request)
            ms = (time.perf_counter() - t) * 1e3
            recheck = PandaRecheck(q.obstacles)
            valid = [tr for tr in result.trajectories if tr.valid]
            rejected = sum(not recheck.verdict(tr, q.start, goal_pose=(q.position, q.orientation, *TOLERANCE)).sound
                           for tr in valid)
            rows.append(dict(status=result.status.value, ms=ms, fallback=result.timing_ms.fallback > 0,
                             field=any(tr.source is Source.FIELD for tr in valid), rejected=rejected, checked=len(valid)))
            print(f"{scene} #{q.seed}: {result.status.value}, {len(valid)} valid, {ms:.0f} ms"
                  f"{', fallback' if rows[-1]['fallback'] else ''}", flush=True)
        lines.append(_row(scene, rows, sum(q is None for q in queries)))
    minutes = (time.perf_counter() - started) / 60
    text = "\n".join([
        "# The Panda in scenes of kinds no model was trained on",
        "",
        f"Machine: {machine_description()}; in-process, on the shared machine. Command: "
        f"`python -m flowmp.bench.panda_novel --queries {args.queries} --seed {args.seed} --scenes {' '.join(args.scenes)}` "
        f"({minutes:.1f} min). Model: {model.id}. Scenes and queries: bench/panda_novel.py's docstring (every goal "
        "reachable by a collision-free IK solution). `no goal`: scenes of the kind where no feasible goal was found "
        "(left out); `field alone`: answers holding a valid trajectory of the field's batch; `fallback ran`: answers "
        "in which the fallback stage ran; `other`: any other status (TIMED_OUT, ...); `re-check`: valid trajectories "
        "Pinocchio + Coal reject, of those returned.",
        "",
        "| scene | queries | no goal | success | field alone | fallback ran | NO_IK | NO_VALID | other | p50 ms | max ms | re-check rejects |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *lines, ""])
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
