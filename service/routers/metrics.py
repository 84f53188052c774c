"""The series behind GET /metrics, rendered as Prometheus text (format 0.0.4) without a
client library: request counts by path, method and status, a latency histogram per
path, plan outcomes by status, and gauges for plans in flight and models loaded."""
from __future__ import annotations

import threading
from collections import defaultdict
from dataclasses import fields

from flowmp.models.requests import StageTimings

BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
KNOWN_PATHS = frozenset({"/plan", "/health", "/ready", "/models", "/robots", "/scenes", "/metrics", "/docs",
                         "/redoc", "/openapi.json"})
KNOWN_METHODS = frozenset({"GET", "POST", "PUT", "PATCH", "DELETE", "HEAD", "OPTIONS"})
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def path_label(path: str) -> str:
    """Bounded label values: unknown paths share one series."""
    return path if path in KNOWN_PATHS else "other"


class Metrics:
    """Thread-safe counters; one per app."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._requests: dict[tuple[str, str, str], int] = defaultdict(int)
        self._latency_buckets: dict[str, list[int]] = defaultdict(lambda: [0] * len(BUCKETS_S))
        self._latency_sum: dict[str, float] = defaultdict(float)
        self._latency_count: dict[str, int] = defaultdict(int)
        self._plans: dict[str, int] = defaultdict(int)
        self._plan_ms_sum: dict[str, float] = defaultdict(float)
        self._in_flight = 0

    def observe_request(self, method: str, path: str, status: int, seconds: float) -> None:
        method = method if method in KNOWN_METHODS else "OTHER"
        path = path_label(path)
        with self._lock:
            self._requests[(path, method, str(status))] += 1
            buckets = self._latency_buckets[path]
            for i, le in enumerate(BUCKETS_S):
                if seconds <= le:
                    buckets[i] += 1
            self._latency_sum[path] += seconds
            self._latency_count[path] += 1

    def observe_plan(self, status: str, timing_ms: StageTimings, validation_ms: float = 0.0,
                     serialisation_ms: float = 0.0) -> None:
        """The planner's stages, and the service's own: resolving the request against its model
        (validation, after the body's parse) and writing the response's JSON (serialisation)."""
        with self._lock:
            self._plans[status] += 1
            for stage in fields(StageTimings):
                self._plan_ms_sum[stage.name] += getattr(timing_ms, stage.name)
            self._plan_ms_sum["validation"] += validation_ms
            self._plan_ms_sum["serialisation"] += serialisation_ms

    def plans_in_flight(self, delta: int) -> None:
        with self._lock:
            self._in_flight += delta

    def render(self, models_loaded: int, ready: bool) -> str:
        out: list[str] = []

        def head(name: str, kind: str, text: str) -> None:
            out.append(f"# HELP {name} {text}")
            out.append(f"# TYPE {name} {kind}")

        with self._lock:
            head("flowmp_http_requests_total", "counter", "HTTP requests by path, method and status code.")
            for (path, method, status), n in sorted(self._requests.items()):
                out.append(f'flowmp_http_requests_total{{path="{path}",method="{method}",status="{status}"}} {n}')
            head("flowmp_http_request_duration_seconds", "histogram", "HTTP request latency by path.")
            for path in sorted(self._latency_count):
                for le, n in zip(BUCKETS_S, self._latency_buckets[path]):
                    out.append(f'flowmp_http_request_duration_seconds_bucket{{path="{path}",le="{le}"}} {n}')
                count = self._latency_count[path]
                out.append(f'flowmp_http_request_duration_seconds_bucket{{path="{path}",le="+Inf"}} {count}')
                out.append(f'flowmp_http_request_duration_seconds_sum{{path="{path}"}} {self._latency_sum[path]:.6f}')
                out.append(f'flowmp_http_request_duration_seconds_count{{path="{path}"}} {count}')
            head("flowmp_plans_total", "counter", "Answered plan requests by plan status.")
            for status, n in sorted(self._plans.items()):
                out.append(f'flowmp_plans_total{{status="{status}"}} {n}')
            head("flowmp_plan_stage_milliseconds_total", "counter", "Planner time summed over plans, by stage.")
            for stage, ms in sorted(self._plan_ms_sum.items()):
                out.append(f'flowmp_plan_stage_milliseconds_total{{stage="{stage}"}} {ms:.3f}')
            head("flowmp_plans_in_flight", "gauge", "Plans queued or running on the planner pool.")
            out.append(f"flowmp_plans_in_flight {self._in_flight}")
        head("flowmp_models_loaded", "gauge", "Checkpoints loaded and warm.")
        out.append(f"flowmp_models_loaded {models_loaded}")
        head("flowmp_ready", "gauge", "1 when POST /plan is open.")
        out.append(f"flowmp_ready {int(ready)}")
        return "\n".join(out) + "\n"

