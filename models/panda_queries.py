"""Held-out Panda queries for the calibration and the benchmark (ARCHITECTURE.md §6): a seeded
scene instance of a family (or a shipped scene) with its picking query, optionally with objects
the model never saw.

Seeds. A dataset's contexts take their scene seeds from a numpy SeedSequence (32-bit draws,
`models.experts.panda.panda_context`); these queries take small fixed bases instead
(`CALIBRATION_SEEDS`, `BENCHMARK_SEEDS`), so they are instances no training run drew (a few
hundred 32-bit draws hit a given million-wide range with odds ~1e-4, and the two ranges are
disjoint from each other).

Unseen objects (`unseen_objects`): 2-4 spheres and boxes, of the sizes a user adds to a planning
scene, in the arm's reach (0.3-0.8 m from the shoulder, above the floor, outside the base's
volume), none touching the arm at the start or the goal (Coal), so the query stays solvable in
principle; whether a path exists around them is for the planners to find.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .panda_collision import PandaCollisionChecker, world_objects
from .panda_scenes import FAMILIES, SHIPPED, intersects_base, sample_panda_scene
from .scenes import Box, Obstacle, Sphere

__all__ = ["PandaHeldOutQuery", "panda_queries", "unseen_objects", "CALIBRATION_SEEDS", "BENCHMARK_SEEDS"]

CALIBRATION_SEEDS = 2_000_000
BENCHMARK_SEEDS = 1_000_000
SHOULDER = np.array([0.0, 0.0, 0.333])


@dataclass(frozen=True)
class PandaHeldOutQuery:
    """scene: the shipped scene's name (its obstacles are the service's), or None for a family
    instance, whose obstacles travel in the request. obstacles: the family's (empty for a shipped
    scene); extra: the unseen objects added. goal: the joint goal the instance's IK chose;
    goal_position / goal_orientation ([x, y, z, w]): the hand pose that goal reaches."""

    family: str
    seed: int
    scene: str | None
    obstacles: tuple[Obstacle, ...]
    extra: tuple[Obstacle, ...]
    scene_obstacles: tuple[Obstacle, ...]    # the shipped scene's (what the service adds itself)
    start: np.ndarray
    goal: np.ndarray
    goal_position: np.ndarray
    goal_orientation: np.ndarray

    @property
    def request_obstacles(self) -> tuple[Obstacle, ...]:
        return self.obstacles + self.extra

    @property
    def all_obstacles(self) -> tuple[Obstacle, ...]:
        return self.scene_obstacles + self.obstacles + self.extra


def unseen_objects(obstacles: tuple[Obstacle, ...], configurations: np.ndarray, rng: np.random.Generator,
                   count: tuple[int, int] = (2, 4), attempts: int = 200) -> tuple[Obstacle, ...]:
    """2-4 spheres and boxes in reach, clear of the arm at each of `configurations` (K, 7) and
    of the base (fewer when the scene leaves no room within `attempts` draws)."""
    wanted = int(rng.integers(count[0], count[1] + 1))
    added: list[Obstacle] = []
    for _ in range(attempts):
        if len(added) == wanted:
            break
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        center = SHOULDER + rng.uniform(0.3, 0.8) * direction
        if not 0.05 <= center[2] <= 1.0:
            continue
        if rng.random() < 0.5:
            candidate: Obstacle = Sphere(tuple(float(c) for c in center), float(rng.uniform(0.04, 0.08)))
        else:
            candidate = Box(tuple(float(c) for c in center), tuple(float(s) for s in rng.uniform(0.05, 0.15, 3)))
        if intersects_base(candidate):
            continue
        checker = PandaCollisionChecker(world_objects([candidate]))
        if checker.configurations_in_collision(np.asarray(configurations, dtype=np.float64)).any():
            continue
        added.append(candidate)
    return tuple(added)


def panda_queries(scene: str, count: int, base_seed: int, extra: bool) -> list[PandaHeldOutQuery]:
    """`count` queries of a family (or a shipped scene) from seeds base_seed, base_seed + 1, ...;
    with `extra`, each gets its own unseen objects (seeded by the same seed)."""
    if scene not in FAMILIES + SHIPPED:
        raise ValueError(f"unknown Panda scene {scene!r}; known: {', '.join(FAMILIES + SHIPPED)}")
    out = []
    for i in range(count):
        seed = base_seed + i
        instance = sample_panda_scene(scene, seed)
        q = instance.query
        shipped = scene in SHIPPED
        added = unseen_objects(instance.obstacles, np.stack([q.start, q.goal]),
                               np.random.default_rng((seed, 17))) if extra else ()
        out.append(PandaHeldOutQuery(
            family=scene, seed=seed, scene=scene if shipped else None,
            obstacles=() if shipped else tuple(instance.obstacles), extra=added,
            scene_obstacles=tuple(instance.obstacles) if shipped else (),
            start=np.array(q.start), goal=np.array(q.goal), goal_position=np.array(q.goal_position),
            goal_orientation=np.array(q.goal_orientation)))
    return out
