"""The one interface every planner in the benchmark shares (issue 3): a `BaselineQuery` in,
`Channels` out, then the same fit -> polish -> time -> verify -> rank stage as the learned
planner (`models.finish.finish`).

A sampler returns Q, Q', Q'' each (batch, horizon, d) in physical phase units (s in [0, 1]),
rest to rest: Q[:, 0] = start, Q[:, -1] = goal, Q' and Q'' zero at both ends.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import numpy as np

from ..collision import CollisionChecker
from ..finish import FinishInputs, Verified, finish, fit_for_horizon
from ..polish import PolishConfig
from ..requests import Channels, Limits, StageTimings
from ..resolve import resolve_limits
from ..robots import Robot
from ..scenes import Obstacle, ObstacleTensors
from .straight_lines import bent_lines

__all__ = ["BaselineQuery", "TrajectorySampler", "UnsupportedQuery", "BentLines", "run_sampler", "fit_for_horizon",
           "rest_to_rest", "sample_checked", "finish_channels", "with_sampling"]


class UnsupportedQuery(ValueError):
    """A query a sampler cannot answer as asked (wrong robot or horizon for its model, ...)."""


@dataclass(frozen=True)
class BaselineQuery:
    """start, goal: (d,) positions; obstacles: the scene's and the request's, together."""

    robot: Robot
    start: np.ndarray
    goal: np.ndarray
    obstacles: tuple[Obstacle, ...]
    batch: int = 25
    horizon: int = 64
    seed: int = 0


@runtime_checkable
class TrajectorySampler(Protocol):
    name: str

    def sample(self, query: BaselineQuery) -> Channels:
        """Q, Q', Q'' (batch, horizon, d) in physical phase units; Q[:, 0] = start, Q[:, -1] = goal."""
        ...


def rest_to_rest(channels: Channels, start: np.ndarray, goal: np.ndarray) -> Channels:
    """The same channels with the endpoint states set exactly: Q = start / goal, Q' = Q'' = 0."""
    q, qd, qdd = channels.q.clone(), channels.qd.clone(), channels.qdd.clone()
    q[:, 0] = q.new_tensor(np.asarray(start, dtype=float))
    q[:, -1] = q.new_tensor(np.asarray(goal, dtype=float))
    qd[:, [0, -1]] = 0.0
    qdd[:, [0, -1]] = 0.0
    return Channels(q, qd, qdd)


@dataclass(frozen=True)
class BentLines(TrajectorySampler):
    """The no-network control (models.baselines.straight_lines.bent_lines) behind the interface."""

    name: str = "bent_lines"
    n_via: int = 6
    bend: float = 0.3

    def sample(self, query: BaselineQuery) -> Channels:
        channels = bent_lines(query.start, query.goal, query.batch, query.horizon, self.n_via, self.bend,
                              np.random.default_rng(query.seed))
        return rest_to_rest(channels, query.start, query.goal)  # the spline's ends are exact only to ~1e-14


def sample_checked(sampler: TrajectorySampler, query: BaselineQuery) -> tuple[Channels, float]:
    """`sampler.sample(query)` with its shape checked, and its wall time in ms."""
    t0 = time.perf_counter()
    channels = sampler.sample(query)
    elapsed = (time.perf_counter() - t0) * 1e3
    expected = (query.batch, query.horizon, query.robot.dof)
    for name in ("q", "qd", "qdd"):
        shape = tuple(getattr(channels, name).shape)
        if shape != expected:
            raise UnsupportedQuery(f"{sampler.name}: channel {name} has shape {shape}, expected {expected}")
    return channels, elapsed


def finish_channels(channels: Channels, query: BaselineQuery, polish_iterations: int, length: int,
                    duration: float | None = None) -> tuple[Verified, StageTimings]:
    """fit -> polish -> time -> verify -> rank with the robot's default limits (ms timings:
    polish and verification; total their sum)."""
    robot = query.robot
    inputs = FinishInputs(robot=robot, checker=CollisionChecker(robot, query.obstacles),
                          fit=fit_for_horizon(query.horizon),
                          obstacles=ObstacleTensors.from_obstacles(query.obstacles, robot.dof),
                          limits=resolve_limits(robot, Limits()),
                          start=np.asarray(query.start, dtype=float), goal=np.asarray(query.goal, dtype=float),
                          length=length, polish=PolishConfig(iterations=polish_iterations), duration=duration)
    return finish(channels, inputs)


def with_sampling(stages: StageTimings, sampling_ms: float) -> StageTimings:
    """A finish's timings with the sampler's time added (sampling, and to the total)."""
    return replace(stages, sampling=sampling_ms, total=stages.total + sampling_ms)


def run_sampler(sampler: TrajectorySampler, query: BaselineQuery, polish_iterations: int, length: int,
                duration: float | None = None) -> tuple[Verified, StageTimings]:
    """Time `sampler.sample(query)`, then fit -> polish -> time -> verify -> rank with the
    robot's default limits. Timings in ms: sampling, polish, verification, total."""
    channels, sampling_ms = sample_checked(sampler, query)
    verified, stages = finish_channels(channels, query, polish_iterations, length, duration)
    return verified, with_sampling(stages, sampling_ms)
