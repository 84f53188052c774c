"""Robots: immutable descriptions of what moves, its limits and its collision geometry.

A `Robot` is built once and never changed; everything that computes with it is a free
function taking the robot as its first argument (Pinocchio's model/data split).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np


class UnknownRobotError(KeyError):
    """Raised for a robot name that is not registered."""


@dataclass(frozen=True)
class Robot:
    """A robot in configuration space of dimension `dof`.

    lower, upper:                 (dof,) position limits (m or rad)
    max_velocity/acceleration/jerk: (dof,) default dynamic limits per axis
    collision_radius:             radius of the point robot's collision sphere (m); 0 for an arm,
                                  whose collision geometry is its links' (models.panda)
    check_step:                   largest travel of any robot point between two collision checks
    joint_names:                  (dof,) the robot's own names of its axes, in configuration order
                                  (the Panda's from its Pinocchio model; x, y, z for point robots)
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
    joint_names: tuple[str, ...]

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
        joint_names=("x", "y", "z")[:dim],
    )


def _panda() -> Robot:
    """The Franka Panda arm: 7 joints, URDF position limits, Franka's dynamic limits (ARCHITECTURE.md §6)."""
    from .panda import panda_model  # Pinocchio and the meshes load only when the arm is asked for

    panda = panda_model()
    return Robot(
        name="panda",
        dof=panda.dof,
        lower=panda.lower.copy(),
        upper=panda.upper.copy(),
        max_velocity=panda.max_velocity.copy(),
        max_acceleration=panda.max_acceleration.copy(),
        max_jerk=panda.max_jerk.copy(),
        collision_radius=0.0,
        check_step=0.01,
        joint_names=tuple(panda.model.names[1:]),
    )


# name -> builder; each robot is built once, on first use (get_robot caches it).
_ROBOTS: dict[str, Callable[[], Robot]] = {
    "point_mass_2d": lambda: _point_mass(2),
    "point_mass_3d": lambda: _point_mass(3),
    "panda": _panda,
}


def robot_names() -> list[str]:
    return sorted(_ROBOTS)


@lru_cache(maxsize=None)
def _built(name: str) -> Robot:
    return _ROBOTS[name]()


def get_robot(name: str) -> Robot:
    if not isinstance(name, str) or name not in _ROBOTS:
        raise UnknownRobotError(f"unknown robot {name!r}; known: {', '.join(robot_names())}")
    return _built(name)
