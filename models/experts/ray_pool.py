"""Expert contexts as Ray tasks (`generate_dataset(..., ray="auto" | ADDRESS)`, ARCHITECTURE.md §2).

Ray is an optional extra (`pip install flowmp[ray]`) and is imported only here, when asked.
Nothing of ours is pickled either way: a task gets plain values (names, integers, the config
as a JSON string) and rebuilds robot, scene and config itself; it returns
`ContextResult.to_bytes()` (np.savez bytes). Each task solves one context on one CPU with
single-threaded torch and BLAS, as a forked worker does, so the dataset is the same as the
local pool's. RRT-Connect seeds still plan in forked children of the Ray worker
(`baselines.ompl_forked`): a Ray worker never draws OMPL random numbers itself.
"""
from __future__ import annotations

import json
from dataclasses import asdict, fields
from typing import Callable, Sequence

from .config import ExpertConfig
from .solver import ContextResult

__all__ = ["solve_with_ray", "config_to_json", "config_from_json"]


def config_to_json(cfg: ExpertConfig) -> str:
    return json.dumps(asdict(cfg))


def config_from_json(text: str) -> ExpertConfig:
    values = json.loads(text)
    kinds = {f.name: f.type for f in fields(ExpertConfig)}
    return ExpertConfig(**{k: tuple(v) if isinstance(v, list) and "tuple" in str(kinds[k]) else v
                           for k, v in values.items()})


def solve_context_bytes(robot_name: str, scene_name: str, index: int, seed: int, per_context: int, horizon: int,
                        config_json: str) -> bytes:
    """One context from plain values, answered as bytes (the body of a Ray task)."""
    from ..robots import get_robot
    from .generation import _worker_init, scene_obstacles
    from .solver import solve_context

    _worker_init()
    robot = get_robot(robot_name)
    return solve_context(robot, scene_obstacles(robot, scene_name), int(index), int(seed), int(per_context),
                         int(horizon), config_from_json(config_json), scene_name).to_bytes()


def _connect(ray, address: str) -> bool:
    """Use the running Ray instance of this process, else connect (`address`: 'auto' is Ray's own
    discovery of the local cluster, 'local' starts a private one). True if this call started it."""
    if ray.is_initialized():
        return False
    ray.init(address=None if address == "local" else address, include_dashboard=False,
             log_to_driver=False, configure_logging=False)
    return True


def solve_with_ray(address: str, robot_name: str, scene_name: str, indices: Sequence[int], seed: int,
                   per_context: int, horizon: int, cfg: ExpertConfig,
                   collect: Callable[[ContextResult], None]) -> int:
    """Solve the contexts `indices` as Ray tasks of one CPU each, handing every result to
    `collect` as it arrives; returns the cluster's CPU count (the cores that could work)."""
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("Ray is not installed: pip install 'flowmp[ray]' (or ray>=2)") from exc

    started = _connect(ray, address)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(solve_context_bytes)
        text = config_to_json(cfg)
        pending = {task.remote(robot_name, scene_name, int(i), int(seed), int(per_context), int(horizon), text): int(i)
                   for i in indices}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                index = pending.pop(ref)
                data = ray.get(ref)
                if not isinstance(data, bytes):
                    raise RuntimeError(f"a Ray task for context {index} returned {type(data).__name__}, not bytes")
                collect(ContextResult.from_bytes(data))
        return max(1, int(ray.cluster_resources().get("CPU", 1)))
    finally:
        if started:
            ray.shutdown()
