"""OMPL RRT-Connect in forked children, so that OMPL's process-global RNG is seeded for each
call alone (it ignores a seed once the process has drawn random numbers): the expert
generator's RRT seeds and the planner's fallback stage both plan this way, so a seeded call
gives the same path whatever ran before it in the process.

Each child writes its path (K, d) float64 to a pipe as .npy bytes (never a pickle), nothing
when it found none, and leaves with os._exit (no exit handlers of the parent run twice).
Children that outlive their time limit plus `GRACE_S` are killed: nothing waits on OMPL
past the caller's deadline.
"""
from __future__ import annotations

import io
import os
import select
import signal
import time
from typing import Sequence

import numpy as np

from ..robots import Robot
from ..scenes import Obstacle

__all__ = ["plan_rrt_isolated", "plan_rrt_isolated_many", "array_to_bytes", "array_from_bytes"]

GRACE_S = 0.5  # beyond its own time limit: simplification and the write back


def array_to_bytes(array: np.ndarray) -> bytes:
    """The .npy encoding of a plain numeric array (no pickle: object arrays are refused)."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    return buffer.getvalue()


def array_from_bytes(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def plan_rrt_isolated(robot: Robot, obstacles: Sequence[Obstacle], start, goal, time_limit: float, seed: int,
                      resolution: float = 0.002) -> np.ndarray | None:
    """plan_rrt_connect in a forked child, seeded with `seed` for this call alone."""
    return plan_rrt_isolated_many(robot, obstacles, start, goal, time_limit, (seed,), resolution)[0]


def plan_rrt_isolated_many(robot: Robot, obstacles: Sequence[Obstacle], start, goal, time_limit: float,
                           seeds: Sequence[int], resolution: float = 0.002,
                           margins: Sequence[float] | None = None,
                           settle_s: float | None = None) -> list[np.ndarray | None]:
    """One RRT-Connect per seed, each in its own forked child, all running at once; the
    paths (or None) in the order of `seeds`. `margins` (one per seed) is the clearance each
    run demands beyond the robot's radius (default: ompl_rrt.DEFAULT_MARGIN). With
    `settle_s`, the others get at most that long once a first path is in (then they are
    stopped): one path now beats two later."""
    from . import ompl_rrt

    margins = list(margins) if margins is not None else [ompl_rrt.DEFAULT_MARGIN] * len(seeds)
    if len(margins) != len(seeds):
        raise ValueError(f"{len(seeds)} seeds but {len(margins)} margins")
    if not hasattr(os, "fork"):  # no fork (Windows): in-process, seeded only on a first call
        return [ompl_rrt.plan_rrt_connect(robot, obstacles, start, goal, time_limit=time_limit, seed=seed,
                                          resolution=resolution, margin=margin) for seed, margin in zip(seeds, margins)]
    children: dict[int, tuple[int, int]] = {}  # read fd -> (index, pid)
    for index, (seed, margin) in enumerate(zip(seeds, margins)):
        read_fd, write_fd = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: plan, send the path, leave without running any exit handlers
            code = 0
            try:
                os.close(read_fd)
                path = ompl_rrt.plan_rrt_connect(robot, obstacles, start, goal, time_limit=time_limit, seed=seed,
                                                 resolution=resolution, margin=margin)
                with os.fdopen(write_fd, "wb") as fh:
                    if path is not None:
                        fh.write(array_to_bytes(np.asarray(path, dtype=np.float64)))
            except BaseException:  # noqa: BLE001 - the parent sees an empty answer
                code = 1
            finally:
                os._exit(code)
        os.close(write_fd)
        children[read_fd] = (index, pid)
    return _collect(children, len(seeds), time.monotonic() + time_limit + GRACE_S, settle_s)


def _collect(children: dict[int, tuple[int, int]], count: int, give_up_at: float,
             settle_s: float | None = None) -> list[np.ndarray | None]:
    paths: list[np.ndarray | None] = [None] * count
    chunks: dict[int, list[bytes]] = {fd: [] for fd in children}
    open_fds = set(children)
    try:
        while open_fds:
            wait = give_up_at - time.monotonic()
            if wait <= 0:
                break
            ready, _, _ = select.select(list(open_fds), [], [], wait)
            for fd in ready:
                data = os.read(fd, 1 << 16)
                if data:
                    chunks[fd].append(data)
                else:  # the child closed its end: its answer is complete
                    open_fds.discard(fd)
                    if chunks[fd]:
                        paths[children[fd][0]] = array_from_bytes(b"".join(chunks[fd])).astype(np.float64, copy=False)
                        if settle_s is not None:
                            give_up_at = min(give_up_at, time.monotonic() + settle_s)
    finally:
        for fd, (_, pid) in children.items():
            if fd in open_fds:  # late: stop it rather than wait past the deadline
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            os.close(fd)
            os.waitpid(pid, 0)
    return paths
