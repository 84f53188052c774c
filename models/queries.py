"""Start/goal queries drawn from free space, shared by expert generation, calibration and
the benchmark (each with its own seed, so benchmark queries are never training contexts)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .robots import Robot
from .scenes import Obstacle, ObstacleTensors, signed_distance


@dataclass(frozen=True)
class Query:
    start: np.ndarray
    goal: np.ndarray


def free_mask(points: np.ndarray, obstacles: tuple[Obstacle, ...], dim: int, clearance: float) -> np.ndarray:
    if not obstacles:
        return np.ones(len(points), dtype=bool)
    sdf = signed_distance(torch.as_tensor(points, dtype=torch.float64),
                          ObstacleTensors.from_obstacles(obstacles, dim, dtype=torch.float64))
    return (sdf.numpy() > clearance)


def sample_queries(robot: Robot, obstacles: tuple[Obstacle, ...], count: int, seed: int,
                   min_distance: float = 1.0, clearance: float = 0.05, bound: float = 0.95) -> list[Query]:
    """`count` (start, goal) pairs, uniform in free space (clearance beyond the robot's radius),
    at least `min_distance` apart, inside `bound` of the limits."""
    rng = np.random.default_rng(seed)
    queries: list[Query] = []
    lo, hi = robot.lower * bound, robot.upper * bound
    while len(queries) < count:
        cand = rng.uniform(lo, hi, size=(4 * count + 16, 2, robot.dof))
        ok = free_mask(cand.reshape(-1, robot.dof), obstacles, robot.dof, robot.collision_radius + clearance)
        ok = ok.reshape(-1, 2).all(axis=1) & (np.linalg.norm(cand[:, 0] - cand[:, 1], axis=1) >= min_distance)
        queries.extend(Query(c[0], c[1]) for c in cand[ok][: count - len(queries)])
    return queries
