"""OMPL RRT-Connect in forked children, so that OMPL's process-global RNG is seeded for each
call alone (it ignores a seed once a process has drawn random numbers): the expert
generator's RRT seeds and the planner's fallback stage both plan this way, so a seeded call
gives the same path whatever ran before it, as long as the forking process itself never draws
OMPL random numbers (a child inherits its parent's RNG; `plan_rrt_isolated_many` warns once
when the parent already has, and seeds are then not honoured).

Each child closes every inherited file descriptor but its own pipe (the server's sockets and
other threads' pipes stay out of it), writes its path (K, d) float64 as .npy bytes (never a
pickle), nothing when it found none, and leaves with os._exit (no exit handlers run twice).
Children still running at the caller's deadline, or at their time limit plus `GRACE_S`, are
killed and reaped; a child that failed is logged. At most `MAX_CHILDREN` plan at once in the
process (one per core), whatever the number of threads asking.
"""
from __future__ import annotations

import io
import logging
import os
import selectors
import signal
import threading
import time
import warnings
from typing import Callable, Sequence

import numpy as np

from ..robots import Robot
from ..scenes import Obstacle

__all__ = ["plan_rrt_isolated", "plan_rrt_isolated_many", "array_to_bytes", "array_from_bytes"]

log = logging.getLogger("flowmp.fallback")

GRACE_S = 0.5  # beyond its own time limit: simplification and the write back
CANCEL_POLL_S = 0.05  # how often a cancellable collection asks whether it was cancelled
MAX_CHILDREN = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
_slots = threading.BoundedSemaphore(MAX_CHILDREN)
_warned_rng = False


def array_to_bytes(array: np.ndarray) -> bytes:
    """The .npy encoding of a plain numeric array (no pickle: object arrays are refused)."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    return buffer.getvalue()


def array_from_bytes(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def plan_rrt_isolated(robot: Robot, obstacles: Sequence[Obstacle], start, goal, time_limit: float, seed: int,
                      resolution: float | None = None, margin: float | None = None) -> np.ndarray | None:
    """plan_rrt_connect in a forked child, seeded with `seed` for this call alone (`margin`:
    default ompl_rrt.DEFAULT_MARGIN)."""
    return plan_rrt_isolated_many(robot, obstacles, start, goal, time_limit, (seed,), resolution,
                                  margins=None if margin is None else [margin])[0]


def plan_rrt_isolated_many(robot: Robot, obstacles: Sequence[Obstacle], start, goal, time_limit: float,
                           seeds: Sequence[int], resolution: float | None = None,
                           margins: Sequence[float] | None = None, first_path: bool = False,
                           deadline_monotonic: float | None = None,
                           simplify_time: float = 0.0,
                           cancelled: Callable[[], bool] | None = None,
                           goals: Sequence | None = None) -> list[np.ndarray | None]:
    """One RRT-Connect per seed, each in its own forked child, all running at once (up to
    MAX_CHILDREN); the paths (or None) in the order of `seeds`.

    margins: one per seed, the clearance each run demands beyond the robot's radius (default
    ompl_rrt.DEFAULT_MARGIN). first_path: keep only the first path in the order of `seeds` (the
    lowest-indexed run that found one), stopping the later runs as soon as it is in: a round
    waits for the runs before it, never for a slower run after it, and which path is kept
    depends on the seeds, not on which child finished first.
    deadline_monotonic: no child outlives it (time.monotonic clock). simplify_time: OMPL's
    simplification budget per path (0: until it converges). cancelled: polled while the
    children run; once it answers True they are killed (a plan cancelled by its caller).
    goals: one goal per seed ((d,) or a set (G, d), see plan_rrt_connect), instead of `goal`."""
    from . import ompl_rrt

    resolution = ompl_rrt.DEFAULT_RESOLUTION if resolution is None else resolution
    margins = list(margins) if margins is not None else [ompl_rrt.DEFAULT_MARGIN] * len(seeds)
    if len(margins) != len(seeds):
        raise ValueError(f"{len(seeds)} seeds but {len(margins)} margins")
    goals = list(goals) if goals is not None else [goal] * len(seeds)
    if len(goals) != len(seeds):
        raise ValueError(f"{len(seeds)} seeds but {len(goals)} goals")
    plan = lambda seed, margin, towards: ompl_rrt.plan_rrt_connect(
        robot, obstacles, start, towards, time_limit=time_limit, seed=seed, resolution=resolution, margin=margin,
        simplify_time=simplify_time)
    if not hasattr(os, "fork"):  # no fork (Windows): in-process, seeded only on a first call
        paths = []
        for job in zip(seeds, margins, goals):
            paths.append(None if first_path and any(p is not None for p in paths) else plan(*job))
        return paths
    _warn_if_rng_started(ompl_rrt)
    paths: list[np.ndarray | None] = [None] * len(seeds)
    for first in range(0, len(seeds), MAX_CHILDREN):  # in batches of at most MAX_CHILDREN
        if cancelled is not None and cancelled():  # no more children for a cancelled plan
            break
        batch = list(range(first, min(first + MAX_CHILDREN, len(seeds))))
        slots = _Slots(len(batch), deadline_monotonic, cancelled)
        if not slots.acquire():  # the deadline passed while other requests' runs held the cores
            break
        try:
            give_up_at = time.monotonic() + time_limit + GRACE_S  # per batch: each gets its time limit
            if deadline_monotonic is not None:
                give_up_at = min(give_up_at, deadline_monotonic)
            children = _fork_children([(seeds[i], margins[i], goals[i]) for i in batch], plan)
            for index, path in zip(batch, _collect(children, len(batch), give_up_at, first_path, cancelled)):
                paths[index] = path
        finally:
            slots.release()
        if first_path and any(p is not None for p in paths):  # later batches come after it in order
            break
    return paths


def _warn_if_rng_started(ompl_rrt) -> None:
    global _warned_rng
    if ompl_rrt.rng_started() and not _warned_rng:
        _warned_rng = True
        warnings.warn("this process has drawn OMPL random numbers itself: forked RRT-Connect runs inherit that "
                      "stream, and their seeds are not honoured", RuntimeWarning, stacklevel=3)


class _Slots:
    """`count` child slots of the process-wide pool, taken all-or-nothing (one caller at a
    time takes its batch, which never exceeds the pool, so callers cannot deadlock holding
    part each), waiting no later than `deadline` (time.monotonic) and, with `cancelled`, in
    slices of CANCEL_POLL_S that ask it between them: a cancelled plan stops waiting at once."""

    _lock = threading.Lock()

    def __init__(self, count: int, deadline: float | None, cancelled: Callable[[], bool] | None = None):
        self.count, self.deadline, self.cancelled, self.held = count, deadline, cancelled, 0

    def _left(self) -> float | None:
        return None if self.deadline is None else max(0.0, self.deadline - time.monotonic())

    def _take(self, lock) -> bool:
        """lock.acquire() until the deadline, or False once it passed or the plan was cancelled."""
        while True:
            if self.cancelled is not None and self.cancelled():
                return False
            left = self._left()
            if self.cancelled is None:
                return lock.acquire(timeout=left) if left is not None else lock.acquire()
            if lock.acquire(timeout=CANCEL_POLL_S if left is None else min(left, CANCEL_POLL_S)):
                return True
            if left is not None and left <= CANCEL_POLL_S:
                return False

    def acquire(self) -> bool:
        if not self._take(self._lock):
            return False
        try:
            while self.held < self.count:
                if not self._take(_slots):
                    self.release()
                    return False
                self.held += 1
            return True
        finally:
            self._lock.release()

    def release(self) -> None:
        for _ in range(self.held):
            _slots.release()
        self.held = 0


def _fork_children(jobs: list[tuple], plan) -> dict[int, tuple[int, int]]:
    """Fork one child per job (seed, margin, goal), each running plan(*job); read fd -> (index,
    pid). On a failure to fork, the children already started are killed and reaped before the
    error propagates."""
    children: dict[int, tuple[int, int]] = {}
    try:
        for index, job in enumerate(jobs):
            read_fd, write_fd = os.pipe()
            try:
                pid = os.fork()
            except BaseException:
                os.close(read_fd)
                os.close(write_fd)
                raise
            if pid == 0:
                _child(read_fd, write_fd, lambda: plan(*job))
            os.close(write_fd)
            children[read_fd] = (index, pid)
    except BaseException:
        _stop(children, set(children))
        raise
    return children


def _child(read_fd: int, write_fd: int, plan) -> None:
    """In the child: keep only the pipe's write end, plan, send, leave at once."""
    code = 0
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.set_wakeup_fd(-1)  # the parent's wakeup fd is closed below
        os.close(read_fd)
        os.closerange(3, write_fd)
        os.closerange(write_fd + 1, os.sysconf("SC_OPEN_MAX") if hasattr(os, "sysconf") else 4096)
        path = plan()
        with os.fdopen(write_fd, "wb") as fh:
            if path is not None:
                fh.write(array_to_bytes(np.asarray(path, dtype=np.float64)))
    except BaseException:  # noqa: BLE001 - reported to the parent by the exit code
        code = 1
        try:
            import traceback

            traceback.print_exc()  # to the inherited stderr: the parent logs only the exit code
        except BaseException:  # noqa: BLE001
            pass
    finally:
        os._exit(code)


def _collect(children: dict[int, tuple[int, int]], count: int, give_up_at: float,
             first_path: bool = False, cancelled: Callable[[], bool] | None = None) -> list[np.ndarray | None]:
    """The children's paths in their order (None: none found, or not in by `give_up_at`); with
    `first_path`, only the lowest-indexed one found, the collection ending once every child
    before it is done."""
    paths: list[np.ndarray | None] = [None] * count
    done = [False] * count
    chunks: dict[int, list[bytes]] = {fd: [] for fd in children}
    open_fds = set(children)
    selector = None
    try:
        selector = selectors.DefaultSelector()  # not select.select: server fds may pass 1024
        for fd in children:
            selector.register(fd, selectors.EVENT_READ)
        while open_fds:
            wait = give_up_at - time.monotonic()
            if wait <= 0 or (cancelled is not None and cancelled()):
                break
            if cancelled is not None:
                wait = min(wait, CANCEL_POLL_S)
            for key, _ in selector.select(wait):
                fd = key.fd
                data = os.read(fd, 1 << 16)
                if data:
                    chunks[fd].append(data)
                    continue
                open_fds.discard(fd)  # the child closed its end: its answer is complete
                selector.unregister(fd)
                done[children[fd][0]] = True
                if chunks[fd]:
                    try:
                        paths[children[fd][0]] = array_from_bytes(b"".join(chunks[fd])).astype(np.float64, copy=False)
                    except ValueError:
                        log.error("RRT-Connect child %d sent an unreadable path", children[fd][1])
                        continue
            if first_path and _first_decided(paths, done):
                break
    finally:
        if selector is not None:
            selector.close()
        _stop(children, open_fds)
    if first_path:
        first = next((i for i, p in enumerate(paths) if p is not None), None)
        paths = [p if i == first else None for i, p in enumerate(paths)]
    return paths


def _first_decided(paths: list[np.ndarray | None], done: list[bool]) -> bool:
    """Whether the first path in order is known: some child has one and every child before it
    is done (without one)."""
    for path, finished in zip(paths, done):
        if path is not None:
            return True
        if not finished:
            return False
    return False


def _stop(children: dict[int, tuple[int, int]], still_open: set[int]) -> None:
    """Kill the children still running, close every read end, reap them all (no zombies)."""
    for fd, (_, pid) in children.items():
        try:
            if fd in still_open:
                os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        finally:
            os.close(fd)
        try:
            _, status = os.waitpid(pid, 0)
        except ChildProcessError:  # reaped by someone else (SIGCHLD ignored): nothing left of it
            continue
        code = os.waitstatus_to_exitcode(status)
        if fd not in still_open and code != 0:
            log.warning("RRT-Connect child %d failed (exit code %d; it writes its traceback to stderr)", pid, code)
