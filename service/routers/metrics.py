"""The series behind GET /metrics, kept with prometheus-client in a registry of the app's own
(several apps may share a process, as in the tests): requests by path, method and status, a
latency histogram per path, plan outcomes by status, latency histograms per planner stage
(queue, sampling, polish, smoothing, verification, fallback, total), the sampler's batch sizes,
queue depths, plans in flight, models loaded and readiness."""
from __future__ import annotations

from dataclasses import fields

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4

from flowmp.models.requests import StageTimings

disable_created_metrics()  # no `_created` series beside every counter and histogram

BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
STAGE_BUCKETS_S = (0.001, 0.0025, *BUCKETS_S)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
# the planner's stages with a histogram (StageTimings fields; "queue" is the service's own)
STAGES = ("sampling", "polish", "smoothing", "verification", "fallback", "total")
KNOWN_PATHS = frozenset({"/plan", "/health", "/ready", "/models", "/metrics", "/robots", "/scenes", "/docs",
                         "/redoc", "/openapi.json"})
KNOWN_METHODS = frozenset({"GET", "POST", "PUT", "PATCH", "DELETE", "HEAD", "OPTIONS"})
CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4  # what generate_latest writes (underscore names)


def path_label(path: str) -> str:
    """Bounded label values: unknown paths share one series."""
    return path if path in KNOWN_PATHS else "other"


class Metrics:
    """One per app, thread-safe (prometheus-client's own locks): the planner's threads, the
    sampler's batcher and the event loop all write here."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self._requests = Counter("flowmp_http_requests", "HTTP requests by path, method and status code.",
                                 ("path", "method", "status"), registry=r)
        self._latency = Histogram("flowmp_http_request_duration_seconds", "HTTP request latency by path.",
                                  ("path",), buckets=BUCKETS_S, registry=r)
        self._plans = Counter("flowmp_plans", "Answered plan requests by plan status.", ("status",), registry=r)
        self._stage_ms = Counter("flowmp_plan_stage_milliseconds", "Planner time summed over plans, by stage.",
                                 ("stage",), registry=r)
        self._stage = Histogram("flowmp_plan_stage_seconds",
                                "Time of one plan in a stage: queue (waiting for a worker), sampling (the "
                                "field's integration, a merged call's wait included), polish, smoothing, "
                                "verification, fallback, total (the planner's).",
                                ("stage",), buckets=STAGE_BUCKETS_S, registry=r)
        self._in_flight = Gauge("flowmp_plans_in_flight", "Plans queued or running on the planner pool.", registry=r)
        self._queued = Gauge("flowmp_plan_queue_depth", "Plans waiting for a planner worker.", registry=r)
        self._batch_queue = Gauge("flowmp_sampler_queue_depth", "Sampler calls waiting to be merged.", registry=r)
        self._batch = Histogram("flowmp_sampler_batch_size", "Plans merged into one sampler call.",
                                buckets=BATCH_BUCKETS, registry=r)
        self._batch_rows = Histogram("flowmp_sampler_batch_trajectories", "Trajectories in one sampler call.",
                                     buckets=(8, 16, 32, 64, 128, 256, 512, 1024, 2048), registry=r)
        self._models = Gauge("flowmp_models_loaded", "Checkpoints loaded and warm.", registry=r)
        self._ready = Gauge("flowmp_ready", "1 when POST /plan is open.", registry=r)
        for stage in ("queue", *STAGES):
            self._stage.labels(stage)  # every stage's series exists from the start (zero counts)

    def observe_request(self, method: str, path: str, status: int, seconds: float) -> None:
        method = method if method in KNOWN_METHODS else "OTHER"
        path = path_label(path)
        self._requests.labels(path, method, str(status)).inc()
        self._latency.labels(path).observe(seconds)

    def observe_plan(self, status: str, timing_ms: StageTimings, validation_ms: float = 0.0,
                     serialisation_ms: float = 0.0) -> None:
        """The planner's stages, and the service's own: resolving the request against its model
        (validation, after the body's parse) and writing the response's JSON (serialisation)."""
        self._plans.labels(status).inc()
        for stage in fields(StageTimings):
            self._stage_ms.labels(stage.name).inc(max(0.0, getattr(timing_ms, stage.name)))
        self._stage_ms.labels("validation").inc(max(0.0, validation_ms))
        self._stage_ms.labels("serialisation").inc(max(0.0, serialisation_ms))
        for stage in STAGES:
            ms = getattr(timing_ms, stage)
            if stage == "fallback" and ms <= 0.0:
                continue  # the fallback's histogram counts the plans where it ran
            self._stage.labels(stage).observe(max(0.0, ms) / 1e3)

    def observe_queue(self, seconds: float) -> None:
        self._stage.labels("queue").observe(seconds)

    def observe_batch(self, plans: int, trajectories: int) -> None:
        self._batch.observe(plans)
        self._batch_rows.observe(trajectories)

    def plans_in_flight(self, delta: int) -> None:
        self._in_flight.inc(delta)

    def plans_queued(self, delta: int) -> None:
        self._queued.inc(delta)

    def sampler_queue(self, depth: int) -> None:
        self._batch_queue.set(depth)

    def render(self, models_loaded: int, ready: bool) -> str:
        self._models.set(models_loaded)
        self._ready.set(int(ready))
        return generate_latest(self.registry).decode()
