"""What the handlers share: the service state (warm model registry, planner pool, metrics),
its typed errors, and `Annotated` dependency aliases so handler signatures read like types."""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request

from flowmp.models.budget import Deadline
from flowmp.models.distance_grid import prepare_scene_field
from flowmp.models.field.checkpoint import LoadedModel
from flowmp.models.planner import plan_resolved
from flowmp.models.registry import ModelRegistry, default_device, shipped_checkpoint_dir
from flowmp.models.requests import FallbackMode, PlanRequest, PlanResult, PlanStatus
from flowmp.models.resolve import ResolvedRequest, resolve_request
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene

from ..batching import PlanRunner
from ..settings import Settings
from .metrics import Metrics

log = logging.getLogger("flowmp.service")

CLIENT_CLOSED = 499  # the status recorded where the client went away before its answer (nothing is sent)
STOP_GRACE_S = 2.0   # how long past its deadline a plan may take to reach its next check
DRAIN_ANSWER_S = 1.0  # of the shutdown grace period, kept for the answers of cancelled plans
WARMUP_TIMEOUT_S = 60.0  # a model's warm-up plan that takes longer: that model is unavailable


class ServiceNotReady(RuntimeError):
    """The models are not loaded (yet, or loading failed): 503."""


class QueueFull(ServiceNotReady):
    """max_concurrency + max_queue plans are already queued or running: 503 with Retry-After."""


class SafetyNetExpired(Exception):
    """A plan ran STOP_GRACE_S past its deadline without reaching a check: answered TIMED_OUT.
    Its own type, so that a TimeoutError raised inside the planner stays a 500."""


class PlanFailed(RuntimeError):
    """The planner raised something other than a typed input error (already logged with its
    traceback): a failure of the service, answered 500 and never relabelled as the client's
    fault. `kind` is the answer's detail type ("out_of_memory", "internal")."""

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
    draining: bool = False  # set on SIGTERM: /ready answers 503, new plans are refused
    errors: list[str] = field(default_factory=list)
    loop: asyncio.AbstractEventLoop | None = None  # the server's, for signal handlers
    in_flight: int = 0  # plans queued or running on the pool
    active: set[threading.Event] = field(default_factory=set)  # their cancel flags
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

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

    def not_ready_reason(self) -> str | None:
        """Why POST /plan is not open (None when it is, with at least one model): GET /ready."""
        if self.draining:
            return "the service is shutting down"
        if not self.ready:
            return "the service is loading its models" if self.loading else \
                "the service has no model registry: " + "; ".join(self.errors or ["not started"])
        if not self.registry.models:
            return "no model is loaded: " + "; ".join(self.errors or ["no checkpoint"])
        return None

    def require_registry(self) -> ModelRegistry:
        if self.draining:
            raise ServiceNotReady("the service is shutting down; retry on another replica")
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
            for model in list(registry.models.values()):
                if self.draining:  # SIGTERM during start-up: no more warm-ups
                    break
                try:
                    await self._warm_up(model)
                except Exception as exc:  # that model is unavailable, the others serve
                    log.exception("warm-up of model %s failed", model.id)
                    reason = f"warm-up failed: {type(exc).__name__}: {exc}"
                    registry = registry.without(model.id, reason)
                    errors.append(f"model {model.id}: {reason}")
        for e in errors:
            log.warning("degraded: %s", e)
        self.errors.extend(errors)
        self.registry = registry
        self.loading = False
        log.info("ready on %s with models: %s", registry.device, ", ".join(sorted(registry.models)) or "none")

    async def _warm_up(self, model: LoadedModel) -> None:
        """One model's warm-up on the pool with its own cancel flag among `active`, so that a
        shutdown during start-up stops it at its next check (cancel_all) instead of waiting
        out WARMUP_TIMEOUT_S."""
        cancel = threading.Event()
        with self._lock:
            self.active.add(cancel)
        job = self.executor.submit(warm_up, model, cancel)
        job.add_done_callback(lambda _: self._forget(cancel))  # when the worker is really free
        try:
            await asyncio.wrap_future(job)
        except asyncio.CancelledError:  # the load itself was cancelled (shutdown)
            cancel.set()
            raise

    def _forget(self, cancel: threading.Event) -> None:
        with self._lock:
            self.active.discard(cancel)

    async def run_plan(self, request: ResolvedRequest,
                       client_gone: Callable[[], Awaitable[object]]) -> PlanResult | None:
        """The planner on the bounded pool, under the request's deadline (models.budget): the
        worker itself stops at it and answers TIMED_OUT. None when `client_gone()` finished first:
        the plan is cancelled (a queued one never starts, a running one stops at its next check).
        QueueFull (503) when max_concurrency + max_queue plans are already in flight."""
        if self.executor is None or self.runner is None:
            raise ServiceNotReady("the planner pool is not running")
        cancel = request.deadline.cancel
        if cancel is None:
            raise ValueError("a served plan needs a cancellable deadline")  # the router builds one
        with self._lock:
            capacity = self.settings.max_concurrency + self.settings.max_queue
            if self.in_flight >= capacity:
                raise QueueFull(f"{self.in_flight} plans are queued or running (this server takes {capacity}: "
                                "FLOWMP_MAX_CONCURRENCY + FLOWMP_MAX_QUEUE); retry shortly")
            self.in_flight += 1
            self.active.add(cancel)
        self.metrics.plans_in_flight(+1)
        job = self.runner.submit(self.executor, plan_resolved, request)  # service.batching
        job.add_done_callback(lambda _: self._finished(cancel))  # when the worker is really free
        waiting, gone = asyncio.wrap_future(job), asyncio.ensure_future(client_gone())
        remaining = request.deadline.remaining()
        try:
            done, _ = await asyncio.wait({waiting, gone}, return_when=asyncio.FIRST_COMPLETED,
                                         timeout=None if remaining is None else remaining + STOP_GRACE_S)
            if waiting in done:
                return waiting.result()
            cancel.set()
            waiting.cancel()  # a queued plan is dropped; a running one sees the flag
            job.add_done_callback(_log_abandoned)
            if gone in done:
                return None
            # the safety net: a stage went on for STOP_GRACE_S past the deadline without a check
            log.warning("a plan ran %.1f s past its deadline; its worker was told to stop", STOP_GRACE_S)
            raise SafetyNetExpired
        except asyncio.CancelledError:  # the handler itself was cancelled (shutdown): stop the worker too
            cancel.set()
            waiting.cancel()
            job.add_done_callback(_log_abandoned)
            raise
        finally:
            gone.cancel()

    def _finished(self, cancel: threading.Event) -> None:
        """A worker's plan ended (or a queued one was dropped): from any thread."""
        with self._lock:
            self.in_flight -= 1
            self.active.discard(cancel)
        self.metrics.plans_in_flight(-1)

    def cancel_all(self) -> int:
        """Tell every queued or running plan to stop (shutdown); how many were told."""
        with self._lock:
            active = list(self.active)
        for cancel in active:
            cancel.set()
        return len(active)

    def begin_drain(self, grace_s: float) -> None:
        """SIGTERM (on the event loop): /ready answers 503 and /plan no longer takes plans; the
        plans in flight may finish until shortly before the grace period ends, then they are
        cancelled so that each still gets its TIMED_OUT answer before the server stops."""
        if self.draining:
            return
        self.draining = True
        stop_after = max(0.0, grace_s - min(DRAIN_ANSWER_S, 0.5 * grace_s))
        log.info("shutting down: %d plans in flight get %.1f s to finish", self.in_flight, stop_after)
        asyncio.get_running_loop().call_later(stop_after, self.cancel_all)


def _log_abandoned(job: Future) -> None:
    """Done-callback of a plan nobody waits for any more (its client went away, the safety net,
    a shutdown): a failure of it is still logged with its traceback."""
    if not job.cancelled() and job.exception() is not None:
        log.error("an abandoned plan failed", exc_info=job.exception())


def warm_up(model: LoadedModel, cancel: threading.Event | None = None) -> None:
    """One small plan without obstacles, the field alone: first-call costs (kernels, caches) are
    paid here (the fallback's RRT-Connect runs in children: nothing of it stays warm)."""
    robot = get_robot(model.robot)
    span = robot.upper - robot.lower
    start = tuple(float(x) for x in robot.lower + 0.25 * span)
    goal = tuple(float(x) for x in robot.upper - 0.25 * span)
    started = time.perf_counter()
    request = PlanRequest(robot=model.robot, model=model.id, start=start, goal=goal, num_trajectories=2,
                          length=int(model.horizon), polish_iterations=2, seed=0, fallback=FallbackMode.NEVER)
    # bounded like any plan: a card whose recommended settings cannot finish a tiny plan is broken
    result = plan_resolved(resolve_request(request, model, Deadline.after(WARMUP_TIMEOUT_S, cancel)))
    if result.status is PlanStatus.TIMED_OUT and cancel is not None and cancel.is_set():
        raise RuntimeError("the warm-up was cancelled: the service is shutting down")
    if result.status is PlanStatus.TIMED_OUT:
        raise TimeoutError(f"a 2-trajectory plan with the card's recommended settings took over {WARMUP_TIMEOUT_S:g} s")
    if robot.is_point and model.scene not in (None, "random"):
        # a dense scene's distance grid (models.distance_grid, points only) is built here, not in a first request
        scene = load_scene(model.scene)
        prepare_scene_field(tuple(scene.obstacles), robot.dof, tuple(robot.lower), tuple(robot.upper))
    log.info("warmed up %s in %.0f ms", model.id, (time.perf_counter() - started) * 1e3)


def get_state(request: Request) -> ServiceState:
    return request.app.state.flowmp


def get_request_id(request: Request) -> str:
    return request.scope.get("state", {}).get("request_id") or "-"


State = Annotated[ServiceState, Depends(get_state)]
RequestId = Annotated[str, Depends(get_request_id)]
