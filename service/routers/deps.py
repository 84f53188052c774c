"""What the handlers share: the service state (warm model registry, planner pool, metrics),
its typed errors, and `Annotated` dependency aliases so handler signatures read like types."""
from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request

from flowmp.models.distance_grid import prepare_scene_field
from flowmp.models.field.checkpoint import LoadedModel
from flowmp.models.planner import plan, plan_resolved
from flowmp.models.registry import ModelRegistry, default_device, shipped_checkpoint_dir
from flowmp.models.requests import FallbackMode, PlanRequest, PlanResult
from flowmp.models.resolve import ResolvedRequest
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene

from ..batching import PlanRunner
from ..settings import Settings
from .metrics import Metrics

log = logging.getLogger("flowmp.service")


class ServiceNotReady(RuntimeError):
    """The models are not loaded (yet, or loading failed): 503."""


class PlanFailed(RuntimeError):
    """The planner raised something other than a typed input error (already logged with its
    traceback). `status_code` is 503 (with Retry-After) when the machine ran out of memory and
    500 for anything else: a failure of the service, never relabelled as the client's fault.
    `kind` is the answer's detail type ("out_of_memory", "internal")."""

    def __init__(self, message: str, status_code: int, kind: str):
        super().__init__(message)
        self.status_code = status_code
        self.kind = kind


@dataclass
class ServiceState:
    """One per app. `registry` is None until loading finishes; `executor` exists while the app runs."""

    settings: Settings
    version: str
    metrics: Metrics = field(default_factory=Metrics)
    registry: ModelRegistry | None = None
    executor: ThreadPoolExecutor | None = None
    runner: "PlanRunner | None" = None  # how the pool runs a plan (service.batching); set with the executor
    loading: bool = True
    errors: list[str] = field(default_factory=list)

    @property
    def ready(self) -> bool:
        return self.registry is not None and self.executor is not None

    @property
    def device(self) -> str:
        if self.registry is not None:
            return str(self.registry.device)
        return self.settings.device or str(default_device())

    def health_status(self) -> str:
        ok = self.ready and bool(self.registry.models) and not self.errors
        return "ok" if ok else "degraded"

    def require_registry(self) -> ModelRegistry:
        if not self.ready:
            if self.loading:
                raise ServiceNotReady("the service is loading its models; retry shortly")
            raise ServiceNotReady("the service has no model registry: " + "; ".join(self.errors or ["not started"]))
        return self.registry

    # --- lifecycle (called by the app's lifespan) ---------------------------------------

    async def load(self) -> None:
        """Load the registry off the event loop, warm every model up, then open /plan."""
        directory = self.settings.checkpoint_dir or shipped_checkpoint_dir()
        try:
            registry = await asyncio.to_thread(ModelRegistry.from_directory, directory, self.settings.device)
        except Exception as exc:  # a broken device string, unreadable directory, ...
            log.exception("loading checkpoints from %s failed", directory)
            self.errors.append(f"loading checkpoints from {directory} failed: {type(exc).__name__}: {exc}")
            self.loading = False
            return
        errors = list(registry.errors)
        if not registry.models:
            errors.append(f"no checkpoint in {directory}")
        if self.settings.warmup and self.executor is not None:
            loop = asyncio.get_running_loop()
            for model in registry.models.values():
                try:
                    await loop.run_in_executor(self.executor, warm_up, model)
                except Exception as exc:
                    log.exception("warm-up of model %s failed", model.id)
                    errors.append(f"model {model.id}: warm-up failed: {type(exc).__name__}: {exc}")
        for e in errors:
            log.warning("degraded: %s", e)
        self.errors.extend(errors)
        self.registry = registry
        self.loading = False
        log.info("ready on %s with models: %s", registry.device, ", ".join(sorted(registry.models)) or "none")

    async def run_plan(self, request: ResolvedRequest, timeout_s: float | None) -> PlanResult:
        """The planner on the bounded pool; raises asyncio.TimeoutError after `timeout_s` (the
        worker finishes its plan in the background and the answer is dropped)."""
        if self.executor is None or self.runner is None:
            raise ServiceNotReady("the planner pool is not running")
        loop = asyncio.get_running_loop()
        future = loop.run_in_executor(self.executor, self.runner.job(plan_resolved, request))
        self.metrics.plans_in_flight(+1)
        try:
            if timeout_s is None:
                return await future
            return await asyncio.wait_for(future, timeout_s)
        finally:
            self.metrics.plans_in_flight(-1)


def warm_up(model: LoadedModel) -> None:
    """One small plan without obstacles, the field alone: first-call costs (kernels, caches) are
    paid here (the fallback's RRT-Connect runs in children: nothing of it stays warm)."""
    robot = get_robot(model.robot)
    span = robot.upper - robot.lower
    start = tuple(float(x) for x in robot.lower + 0.25 * span)
    goal = tuple(float(x) for x in robot.upper - 0.25 * span)
    started = time.perf_counter()
    plan(model, PlanRequest(robot=model.robot, model=model.id, start=start, goal=goal, num_trajectories=2,
                            length=int(model.horizon), polish_iterations=2, seed=0, fallback=FallbackMode.NEVER))
    if model.scene not in (None, "random"):
        # a dense scene's distance grid (models.distance_grid) is built here, not in a first request
        scene = load_scene(model.scene)
        prepare_scene_field(tuple(scene.obstacles), robot.dof, tuple(robot.lower), tuple(robot.upper))
    log.info("warmed up %s in %.0f ms", model.id, (time.perf_counter() - started) * 1e3)


def get_state(request: Request) -> ServiceState:
    return request.app.state.flowmp


def get_request_id(request: Request) -> str:
    return request.scope.get("state", {}).get("request_id") or "-"


State = Annotated[ServiceState, Depends(get_state)]
RequestId = Annotated[str, Depends(get_request_id)]
