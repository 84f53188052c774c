"""Dynamic micro-batching of the sampler (ARCHITECTURE.md §12): concurrent plans of one model
with the same solver and step count share one network evaluation per solver stage.

What is merged, and what is not. The network's rows are independent, so the plans' noisy
states are stacked and evaluated in one call; everything that differs between requests stays
per request: the noise (each plan draws it from its own seeded generator), the condition
(start, goal), the guidance (obstacles and weights) and the endpoint inpainting
(models.sampler.sample_flow_batch), and the whole finish after the sampler (fit, polish,
verification, fallback), which runs on the plan's own worker. A seeded answer is therefore the
same whether or not its sampling was merged (tests/test_batching.py compares them bit for bit).

Threads. The event loop only hands plans to the planner pool (`PlanRunner.job`). With
batching on, at most `max_concurrency` plans compute at a time (`ComputeSlots`); a plan gives
its slot up while it waits for its merged call, and the batcher's own thread takes a slot for
the call, so the cores are never oversubscribed however many plans wait. The batcher collects
calls while it is busy; when it is idle, a call waits at most `wait_s` for others to join.
"""
from __future__ import annotations

import contextvars
import logging
import threading
import time
from collections import deque
from concurrent.futures import Executor, Future
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import torch

from flowmp.models.budget import Deadline, PlanInterrupted
from flowmp.models.field.checkpoint import LoadedModel
from flowmp.models.requests import GuidanceWeights, PlanResult, Solver
from flowmp.models.resolve import ResolvedRequest
from flowmp.models.sampler import FlowSample, SamplingTask, sample_flow_batch
from flowmp.models.scenes import ObstacleTensors

from .routers.metrics import Metrics

log = logging.getLogger("flowmp.service")

# A merged call's rows are capped so that its activations stay bounded (a plan larger than the
# cap still runs, alone): 32 plans of 25 trajectories fit.
MAX_BATCH_ROWS = 1024


class ComputeSlots:
    """At most `n` threads compute at a time: plan workers and the batcher's thread."""

    def __init__(self, n: int):
        self._semaphore = threading.Semaphore(n)

    @contextmanager
    def held(self) -> Iterator[None]:
        self._semaphore.acquire()
        try:
            yield
        finally:
            self._semaphore.release()

    @contextmanager
    def released(self) -> Iterator[None]:
        """Give a held slot up for the duration (a wait that computes nothing)."""
        self._semaphore.release()
        try:
            yield
        finally:
            self._semaphore.acquire()


@dataclass(frozen=True)
class BatchKey:
    """What merged calls must share: they are integrated in lockstep by one model."""

    model_id: str
    solver: Solver
    steps: int


@dataclass(frozen=True, eq=False)  # compared by identity
class _Call:
    key: BatchKey
    model: LoadedModel
    task: SamplingTask
    future: Future
    queued: float  # time.monotonic()


class BatcherClosed(PlanInterrupted):
    """The service is shutting down: a sampler call that was still waiting is not run (its plan
    is interrupted like a cancelled one and answers TIMED_OUT)."""

    def __init__(self) -> None:
        super().__init__(cancelled=True)
        self.args = ("the service is shutting down",)


class SamplerBatcher:
    """A `models.sampler.FlowSampler` for the planner's threads: each call is queued, merged
    with the queued calls of the same `BatchKey` (oldest first, at most `max_batch` plans and
    MAX_BATCH_ROWS trajectories) and run on the batcher's thread; the caller waits, its compute
    slot given up."""

    def __init__(self, max_batch: int, wait_s: float, slots: ComputeSlots, metrics: Metrics,
                 max_rows: int = MAX_BATCH_ROWS):
        self.max_batch, self.wait_s, self.max_rows = max_batch, wait_s, max_rows
        self.slots, self.metrics = slots, metrics
        self._queue: deque[_Call] = deque()
        self._changed = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._serve, name="flowmp-batcher", daemon=True)
        self._thread.start()

    def close(self) -> None:
        with self._changed:
            self._closed = True
            waiting = list(self._queue)
            self._queue.clear()
            self._changed.notify_all()
        for call in waiting:
            call.future.set_exception(BatcherClosed())
        if self._thread is not None:
            self._thread.join(timeout=30)

    def __call__(self, model: LoadedModel, start: np.ndarray, goal: np.ndarray, batch: int,
                 obstacles: ObstacleTensors, collision_radius: float, weights: GuidanceWeights, steps: int,
                 solver: Solver, generator: torch.Generator | None = None, *,
                 deadline: Deadline | None = None) -> FlowSample:
        """Called by a plan worker that holds a compute slot (PlanRunner); `goal` (d,) or
        (batch, d), as sample_flow's."""
        task = SamplingTask(start, goal, batch, obstacles, collision_radius, weights, generator, deadline=deadline)
        call = _Call(BatchKey(model.id, solver, steps), model, task, Future(), time.monotonic())
        with self._changed:
            if self._closed:
                raise BatcherClosed()
            self._queue.append(call)
            self.metrics.sampler_queue(len(self._queue))
            self._changed.notify_all()
        with self.slots.released():
            return call.future.result()

    # --- the batcher's thread ------------------------------------------------------------

    def _fits(self, key: BatchKey) -> tuple[int, int]:
        """How many queued calls of `key` the next batch takes (and their rows), oldest first."""
        plans = rows = 0
        for call in self._queue:
            if call.key != key:
                continue
            if plans and (plans == self.max_batch or rows + call.task.batch > self.max_rows):
                break
            plans, rows = plans + 1, rows + call.task.batch
        return plans, rows

    def _next_batch(self) -> list[_Call] | None:
        """Wait for a call, then for company until the oldest call has waited wait_s (at once
        when the batch is full; calls that queued while a batch ran have waited already)."""
        with self._changed:
            while not self._queue and not self._closed:
                self._changed.wait()
            if self._closed:
                return None
            key = self._queue[0].key
            closes = self._queue[0].queued + self.wait_s
            while True:
                plans, rows = self._fits(key)
                left = closes - time.monotonic()
                if plans == self.max_batch or rows >= self.max_rows or left <= 0 or self._closed:
                    break
                self._changed.wait(left)
            if self._closed:  # close() has failed the queued calls
                return None
            taken, kept = [], deque()
            for call in self._queue:
                (taken if call.key == key and len(taken) < plans else kept).append(call)
            self._queue = kept
            self.metrics.sampler_queue(len(kept))
            return taken

    def _serve(self) -> None:
        while (batch := self._next_batch()) is not None:
            with self.slots.held():
                try:
                    self._run(batch)
                except BaseException as exc:  # noqa: BLE001 - no caller may wait forever
                    log.exception("the sampler's batcher failed")
                    for call in batch:
                        if not call.future.done():
                            call.future.set_exception(exc)

    def _run(self, batch: list[_Call]) -> None:
        # a plan already past its deadline (or cancelled) is not sampled: its planner answers TIMED_OUT
        late = [c for c in batch if c.task.deadline is not None and c.task.deadline.expired()]
        for call in late:
            call.future.set_exception(PlanInterrupted(call.task.deadline.cancelled))
        batch = [c for c in batch if c not in late]
        if not batch:
            return
        key, model = batch[0].key, batch[0].model
        # the noise generators' states, so that a call run again alone draws the same noise
        states = [None if c.task.generator is None else c.task.generator.get_state() for c in batch]
        try:
            samples = sample_flow_batch(model, [c.task for c in batch], key.steps, key.solver)
        except Exception as exc:  # noqa: BLE001 - handed to the callers, whose plans answer it
            if len(batch) == 1 or isinstance(exc, PlanInterrupted):  # every deadline passed: all answer TIMED_OUT
                for call in batch:
                    call.future.set_exception(exc)
                return
            # one call's trouble must not fail the others: each alone, and its own error to each
            log.warning("a merged sampler call of %d plans failed (%s: %s); running them one by one",
                        len(batch), type(exc).__name__, exc)
            for call, state in zip(batch, states):
                if state is not None:
                    call.task.generator.set_state(state)
                self._run([call])
            return
        self.metrics.observe_batch(len(batch), sum(c.task.batch for c in batch))
        for call, sample in zip(batch, samples):
            call.future.set_result(sample)


class PlanRunner:
    """How the planner pool runs one plan: the planner itself (max_batch 1), or the planner
    holding a compute slot with the batcher as its sampler. `threads` is the pool's size."""

    def __init__(self, max_concurrency: int, max_batch: int, batch_wait_ms: float, metrics: Metrics):
        self.metrics = metrics
        self.max_concurrency = max_concurrency
        self.slots = ComputeSlots(max_concurrency)
        self.batcher = (SamplerBatcher(max_batch, batch_wait_ms / 1e3, self.slots, metrics)
                        if max_batch > 1 else None)

    @property
    def threads(self) -> int:
        # with batching, up to max_batch workers wait for a merged call without computing
        return self.max_concurrency + (self.batcher.max_batch if self.batcher is not None else 0)

    def start(self) -> None:
        if self.batcher is not None:
            self.batcher.start()

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.close()

    def submit(self, executor: Executor, plan: Callable[..., PlanResult], request: ResolvedRequest) -> Future:
        """One plan on the pool (called on the event loop): counted as queued until it computes
        or is dropped before it started, run in the caller's context (the logs' request id)."""
        enqueued = time.perf_counter()
        context = contextvars.copy_context()
        self.metrics.plans_queued(+1)

        def started() -> None:
            self.metrics.plans_queued(-1)
            self.metrics.observe_queue(time.perf_counter() - enqueued)

        def run() -> PlanResult:
            if self.batcher is None:
                started()
                return plan(request)
            with self.slots.held():
                started()
                return plan(request, sampler=self.batcher)

        future = executor.submit(context.run, run)
        future.add_done_callback(lambda f: self.metrics.plans_queued(-1) if f.cancelled() else None)
        return future
