"""Robots: immutable descriptions of what moves, its limits and its collision geometry.

A `Robot` is built once and never changed; everything that computes with it is a free
function taking the robot as its first argument (Pinocchio's model/data split).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class UnknownRobotError(KeyError):
    """Raised for a robot name that is not registered."""


@dataclass(frozen=True)
class Robot:
    """A robot in configuration space of dimension `dof`.

    lower, upper:                 (dof,) position limits (m or rad)
    max_velocity/acceleration/jerk: (dof,) default dynamic limits per axis
    collision_radius:             radius of the point robot's collision sphere (m)
    check_step:                   largest travel of any robot point between two collision checks
    """

    name: str
    dof: int
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    max_jerk: np.ndarray
    collision_radius: float
    check_step: float

    @property
    def is_point(self) -> bool:
        return self.name.startswith("point_mass")

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))


def _point_mass(dim: int) -> Robot:
    ones = np.ones(dim)
    return Robot(
        name=f"point_mass_{dim}d",
        dof=dim,
        lower=-ones,
        upper=ones.copy(),
        max_velocity=1.0 * ones,
        max_acceleration=2.0 * ones,
        max_jerk=10.0 * ones,
        collision_radius=0.01,
        check_step=0.005,
    )


_ROBOTS: dict[str, Robot] = {r.name: r for r in (_point_mass(2), _point_mass(3))}


def robot_names() -> list[str]:
    return sorted(_ROBOTS)


def get_robot(name: str) -> Robot:
    try:
        return _ROBOTS[name]
    except KeyError:
        raise UnknownRobotError(f"unknown robot {name!r}; known: {', '.join(robot_names())}") from None
