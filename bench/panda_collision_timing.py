"""Time the Panda's exact collision check (models/panda_collision.py): 25 trajectories x 64
waypoints against 20 world objects (spheres, turned boxes, cylinders), once at the waypoints
alone and once through `check`, sub-steps included. Single-threaded; best of five.

    python -m flowmp.bench.panda_collision_timing
"""
from __future__ import annotations

import time

import numpy as np

from flowmp.models.panda import READY, panda_model
from flowmp.models.panda_collision import PandaCollisionChecker, WorldBox, WorldCylinder, WorldObject, WorldSphere


def world(rng: np.random.Generator, cluttered: bool, count: int = 20) -> list[WorldObject]:
    """`count` objects in the arm's workspace (cluttered) or around it, beyond 1.3 m from its axis."""
    objects: list[WorldObject] = []
    while len(objects) < count:
        c = rng.uniform([-0.9, -0.9, 0.0], [0.9, 0.9, 1.2])
        if not cluttered:
            c[:2] *= 1.3 / max(np.linalg.norm(c[:2]), 1e-3)
        kind = len(objects) % 3
        if kind == 0:
            objects.append(WorldSphere(tuple(c), float(rng.uniform(0.03, 0.1))))
        elif kind == 1:
            objects.append(WorldBox(tuple(c), tuple(rng.uniform(0.05, 0.2, 3)), (0.0, 0.0, np.sin(0.3), np.cos(0.3))))
        else:
            objects.append(WorldCylinder(tuple(c), float(rng.uniform(0.02, 0.06)), float(rng.uniform(0.1, 0.3))))
    return objects


def trajectories(rng: np.random.Generator, n: int = 25, length: int = 64) -> np.ndarray:
    """n rest-to-rest motions (quintic in phase) between configurations within 0.6 rad of ready."""
    panda = panda_model()
    s = np.linspace(0.0, 1.0, length)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    start = np.clip(np.array(READY) + rng.uniform(-0.6, 0.6, (n, 7)), panda.lower, panda.upper)
    goal = np.clip(np.array(READY) + rng.uniform(-0.6, 0.6, (n, 7)), panda.lower, panda.upper)
    return start[:, None] + s[None, :, None] * (goal - start)[:, None]


def best_of(fn, repeats: int = 5) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    rng = np.random.default_rng(0)
    q = trajectories(rng)
    for cluttered in (False, True):
        checker = PandaCollisionChecker(world(rng, cluttered))
        t_way, hits = best_of(lambda: checker.configurations_in_collision(q.reshape(-1, 7)))
        t_check, report = best_of(lambda: checker.check(q))
        dense = int(checker.substeps(q).sum()) + len(q)
        print(f"{'cluttered' if cluttered else 'around the arm'}: {q.shape[0]} x {q.shape[1]} waypoints "
              f"{t_way * 1e3:.1f} ms ({int(hits.sum())} in collision); check with sub-steps "
              f"{t_check * 1e3:.1f} ms ({int(report.checked.sum())} of {dense} configurations checked, "
              f"{int(report.collision_free.sum())}/{len(q)} free)")


if __name__ == "__main__":
    main()
