"""generate_dataset: every context solved on its own core (forked workers here, or Ray tasks),
assembled into an ExpertSet."""
from __future__ import annotations

import datetime as _dt
import multiprocessing as mp
import os
import subprocess
import time
import traceback
import warnings
from dataclasses import asdict, replace
from multiprocessing.connection import wait
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..robots import Robot, get_robot
from ..scenes import load_scene
from .config import ExpertConfig, default_config
from .dataset import ExpertSet
from .solver import ContextResult, solve_context

__all__ = ["generate_dataset", "code_version", "scene_obstacles"]


def _openblas_threads(count: int | None) -> int | None:
    """Set the thread count of every OpenBLAS loaded in this process (numpy's, scipy's);
    returns the previous count of the first one, None if none was found. One process per
    core must not also run BLAS thread pools: oversubscribed, the 28 x 28 eigh of each
    CMA-ES generation took 64 ms instead of 0.4 ms on this machine."""
    import ctypes
    import re

    try:
        with open("/proc/self/maps") as fh:
            libs = sorted(set(re.findall(r"(/\S+openblas\S*\.so[.\d]*)", fh.read())))
    except OSError:
        return None
    previous = None
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                     "openblas_set_num_threads"):
            setter, getter = getattr(lib, name, None), getattr(lib, name.replace("_set_", "_get_"), None)
            if setter is None:
                continue
            if getter is not None and previous is None:
                previous = int(getter())
            if count is not None:
                setter(ctypes.c_int(int(count)))
            break
    return previous


def _worker_init() -> None:
    torch.set_num_threads(1)
    _openblas_threads(1)


def _serve(tasks: list[tuple], link) -> None:
    """A forked worker: solve the context whose index arrives on `link`, answer b"R" and the
    result's bytes (or b"E" and the traceback); an empty message or a closed link ends it."""
    _worker_init()
    while True:
        try:
            message = link.recv_bytes()
        except EOFError:
            return
        if not message:
            return
        try:
            reply = b"R" + solve_context(*tasks[int.from_bytes(message, "little")]).to_bytes()
        except Exception:  # noqa: BLE001 - reported to the parent, which raises
            reply = b"E" + traceback.format_exc().encode()
        link.send_bytes(reply)


def _solve_forked(tasks: list[tuple], workers: int, collect: Callable[[ContextResult], None]) -> None:
    """Solve `tasks` in `workers` forked processes, each handed the next context index when
    it answers (RRT-seeded contexts take far longer than the rest). The workers inherit the
    tasks with the fork and answer with ContextResult.to_bytes, so nothing is pickled either
    way (a multiprocessing.Pool pickles every task and result). A worker's exception is
    raised here with its traceback."""
    fork = mp.get_context("fork")
    links, procs = [], []
    finished = False
    try:
        for _ in range(workers):
            parent_end, child_end = fork.Pipe()
            proc = fork.Process(target=_serve, args=(tasks, child_end), daemon=True)
            proc.start()
            child_end.close()
            links.append(parent_end)
            procs.append(proc)
        queue = iter(range(len(tasks)))
        busy: dict = {}  # link -> the context index it is solving

        def hand_out(link) -> None:
            index = next(queue, None)
            if index is not None:
                link.send_bytes(index.to_bytes(8, "little"))
                busy[link] = index

        for link in links:
            hand_out(link)
        while busy:
            for link in wait(list(busy)):
                index = busy.pop(link)
                try:
                    reply = link.recv_bytes()
                except EOFError:
                    raise RuntimeError(f"an expert worker died while solving context {index}") from None
                if reply[:1] != b"R":
                    raise RuntimeError(f"context {index} failed in an expert worker:\n{reply[1:].decode()}")
                collect(ContextResult.from_bytes(reply[1:]))
                hand_out(link)
        finished = True
    finally:
        for link, proc in zip(links, procs):
            if finished:
                link.send_bytes(b"")
            else:
                proc.terminate()
            link.close()
            proc.join()


def code_version() -> str:
    """`git describe --always --dirty` of the source tree, else the installed version."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=here, capture_output=True,
                             text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            return f"git:{out.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        from importlib.metadata import version

        return f"flowmp {version('flowmp')}"
    except Exception:  # noqa: BLE001 - not installed
        return "unknown"


def scene_obstacles(robot: Robot, scene_name: str):
    """The obstacles every context of `scene_name` shares, or None where each context has its
    own: a point robot's "random", every Panda scene (one `sample_panda_scene` per context)."""
    if not robot.is_point:
        from .panda import PANDA_SCENES

        if scene_name not in PANDA_SCENES:
            raise ValueError(f"robot {robot.name!r} plans in the Panda scenes: {', '.join(PANDA_SCENES)}; "
                             f"got {scene_name!r}")
        return None
    if scene_name == "random":
        return None
    scene = load_scene(scene_name)
    if scene.dim != robot.dof:
        raise ValueError(f"scene {scene_name!r} is {scene.dim}-D, robot {robot.name!r} has {robot.dof} dof")
    return scene.obstacles


def generate_dataset(robot: Robot | str, scene_name: str, contexts: int, per_context: int, seed: int,
                     horizon: int = 64, n_via: int | None = None, workers: int | None = None,
                     progress: bool = True, config: ExpertConfig | None = None,
                     ray: str | None = None) -> ExpertSet:
    """Expert set of `contexts` contexts in scene `scene_name` ("random": a fresh random
    obstacle field per context; for the Panda a scene family of models/panda_scenes.py or
    "panda-random", every family in turn, one seeded instance per context), `per_context`
    noisy copies per distinct optimum.

    n_via None: the robot's and scene's default (8; 14 for maze2d; 6 for the Panda). workers
    None: all cores; 1 runs in this process. ray: solve the contexts as Ray tasks instead
    ("auto": the Ray cluster of this machine, an address, or "local": a private instance;
    a Ray instance this process already runs is used as it is). The result depends on (robot,
    scene, contexts, per_context, seed, horizon, config) only, not on workers or Ray.
    """
    if isinstance(robot, str):
        robot = get_robot(robot)
    if contexts < 0 or per_context < 1 or horizon < 2:
        raise ValueError("need contexts >= 0, per_context >= 1, horizon >= 2")
    cfg = config or default_config(scene_name, robot.name)
    if n_via is not None:
        cfg = replace(cfg, n_via=int(n_via))
    obstacles = scene_obstacles(robot, scene_name)
    workers = (os.cpu_count() or 1) if workers is None else max(1, int(workers))
    tasks = [(robot, obstacles, i, int(seed), int(per_context), int(horizon), cfg, scene_name)
             for i in range(contexts)]

    from tqdm import tqdm
    from ..baselines import ompl_rrt

    t0 = time.perf_counter()
    results: list[ContextResult] = []
    bar = tqdm(total=contexts, desc=f"experts {robot.name}/{scene_name}", disable=not progress, unit="ctx")
    solved = 0

    def collect(res: ContextResult) -> None:
        nonlocal solved
        results.append(res)
        solved += res.copies_kept > 0
        bar.update(1)
        bar.set_postfix(solved=f"{solved}/{len(results)}", traj=sum(r.copies_kept for r in results), refresh=False)

    if ompl_rrt.rng_started():
        warnings.warn("this process has already drawn OMPL random numbers, so OMPL cannot be seeded: RRT-seeded "
                      "contexts depend on that history (generate in a process that has not run OMPL)",
                      RuntimeWarning, stacklevel=2)
    if workers > 1 and "fork" not in mp.get_all_start_methods():
        warnings.warn("no fork on this platform: the contexts are solved in this process", RuntimeWarning,
                      stacklevel=2)
        workers = 1
    if ray is not None:
        from .ray_pool import solve_with_ray

        workers = solve_with_ray(ray, robot.name, scene_name, range(contexts), int(seed), int(per_context),
                                 int(horizon), cfg, collect)
    elif workers == 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        blas = _openblas_threads(1)
        try:
            for task in tasks:
                collect(solve_context(*task))
        finally:
            torch.set_num_threads(threads)
            if blas is not None:
                _openblas_threads(blas)
    else:
        # forked workers inherit this process's OMPL RNG state: untouched, see plan_rrt_isolated
        _solve_forked(tasks, min(workers, max(contexts, 1)), collect)
    bar.close()
    elapsed = time.perf_counter() - t0
    cores = min(workers, max(contexts, 1))  # those that had a context to solve
    return _assemble(robot, scene_name, results, per_context, int(seed), horizon, cfg, elapsed, workers, cores,
                     "ray" if ray is not None else "local")


def _assemble(robot: Robot, scene_name: str, results: list[ContextResult], per_context: int, seed: int,
              horizon: int, cfg: ExpertConfig, elapsed: float, workers: int, cores: int, pool: str) -> ExpertSet:
    d = robot.dof
    results = sorted(results, key=lambda r: r.index)
    kept = [r for r in results if r.copies_kept > 0]

    def cat(name, shape_tail, dtype=np.float32):
        parts = [getattr(r, name) for r in kept]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,) + shape_tail, dtype=dtype)

    q, qd, qdd = (cat(n, (horizon, d)) for n in ("q", "qd", "qdd"))
    start = np.concatenate([np.repeat(r.start[None], r.copies_kept, 0) for r in kept]) if kept else np.zeros((0, d))
    goal = np.concatenate([np.repeat(r.goal[None], r.copies_kept, 0) for r in kept]) if kept else np.zeros((0, d))
    context = np.concatenate([np.full(r.copies_kept, r.index, dtype=np.int64) for r in kept]) if kept else np.zeros(0, np.int64)
    tried = sum(r.copies_tried for r in results)
    n_kept = sum(r.copies_kept for r in results)
    solved = sum(r.optima > 0 for r in results)
    by_rrt = sum(r.solved_by == "rrt" and r.optima > 0 for r in results)
    seconds = [r.seconds for r in results]
    cpu = [r.cpu_seconds for r in results]
    clear = [r.min_clearance for r in kept]
    opt_clear = [c for r in results for c in r.optimum_clearance]
    metadata = {
        "robot": robot.name,
        "scene": scene_name,
        "horizon": int(horizon),
        "seed": int(seed),
        "n_via": int(cfg.n_via),
        "contexts": len(results),
        "contexts_solved": int(solved),
        "solved_fraction": solved / len(results) if results else 0.0,
        "per_context": int(per_context),
        "counts": {
            "trajectories": int(len(q)),
            "contexts_with_trajectories": len(kept),
            "optima": int(sum(r.optima for r in results)),
            "contexts_solved_by_rrt": int(by_rrt),
            "contexts_without_context": int(sum(not np.all(np.isfinite(r.start)) for r in results)),
            "copies_tried": int(tried),
            "copies_kept": int(n_kept),
        },
        "kept_fraction": n_kept / tried if tried else 0.0,
        "noise": {"sigma": f"min({cfg.noise_max}, {cfg.noise_fraction} * optimum clearance) per via-point",
                  "noise_max": cfg.noise_max, "noise_fraction": cfg.noise_fraction},
        "clearance": {"min": float(min(clear)) if clear else None,
                      "optimum_mean": float(np.mean(opt_clear)) if opt_clear else None,
                      "optimum_min": float(np.min(opt_clear)) if opt_clear else None},
        "timing": {"seconds": round(elapsed, 3), "workers": int(workers), "pool": pool,
                   "seconds_per_context": float(np.mean(seconds)) if seconds else None,
                   "cpu_seconds_per_context": float(np.mean(cpu)) if cpu else None,
                   # wall-clock throughput of the cores that had work, and of one core's CPU time
                   "contexts_per_second_per_core": len(results) / (elapsed * cores) if elapsed > 0 else None,
                   "contexts_per_cpu_second": len(results) / sum(cpu) if sum(cpu) > 0 else None},
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "code_version": code_version(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if scene_name == "random" or not robot.is_point:
        metadata["context_obstacles"] = {str(r.index): list(r.obstacles) for r in results}
    if not robot.is_point:  # each context's scene instance: sample_panda_scene(family, scene_seed)
        metadata["context_scenes"] = {str(r.index): {"family": r.family, "scene_seed": r.scene_seed}
                                      for r in results}
    return ExpertSet(q=q, qd=qd, qdd=qdd, start=start.astype(np.float32), goal=goal.astype(np.float32),
                     context=context, metadata=metadata)

