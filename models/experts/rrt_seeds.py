"""OMPL RRT-Connect seeds for the contexts that no CMA-ES restart solves, each planned in a
forked child so that OMPL's process-global RNG is seeded for that call alone."""
from __future__ import annotations

import io
import os
from typing import Sequence

import numpy as np

from ..robots import Robot
from ..scenes import Obstacle

__all__ = ["plan_rrt_isolated", "array_to_bytes", "array_from_bytes"]


def array_to_bytes(array: np.ndarray) -> bytes:
    """The .npy encoding of a plain numeric array (no pickle: object arrays are refused)."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    return buffer.getvalue()


def array_from_bytes(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def plan_rrt_isolated(robot: Robot, obstacles: Sequence[Obstacle], start, goal, time_limit: float, seed: int,
                      resolution: float = 0.002) -> np.ndarray | None:
    """plan_rrt_connect in a forked child, so that OMPL's global RNG is seeded for this
    call alone (it ignores a seed once the process has drawn random numbers). The child
    writes the path (K, d) float64 to a pipe as .npy bytes, nothing when there is none."""
    from ..baselines import ompl_rrt

    if not hasattr(os, "fork"):
        return ompl_rrt.plan_rrt_connect(robot, obstacles, start, goal, time_limit=time_limit, seed=seed,
                                         resolution=resolution)
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: plan, send the path, leave without running any exit handlers
        code = 0
        try:
            os.close(read_fd)
            path = ompl_rrt.plan_rrt_connect(robot, obstacles, start, goal, time_limit=time_limit, seed=seed,
                                             resolution=resolution)
            with os.fdopen(write_fd, "wb") as fh:
                if path is not None:
                    fh.write(array_to_bytes(np.asarray(path, dtype=np.float64)))
        except BaseException:  # noqa: BLE001 - the parent sees an empty answer
            code = 1
        finally:
            os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as fh:
        data = fh.read()
    os.waitpid(pid, 0)
    return array_from_bytes(data).astype(np.float64, copy=False) if data else None
