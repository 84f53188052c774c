"""The FastAPI application: `create_app(settings)` wires the routers, the lifespan that loads
the model registry once (off the event loop, after the server already answers /health), the
ASGI middleware (request id + metrics + last-resort error guard, body-size limit) and the
exception handlers that give every error the same JSON shape:

    {"detail": [{"field": "start", "reason": "...", ...}], "request_id": "..."}

Status codes (ARCHITECTURE.md §7): malformed input or work over a server bound 422, missing or
wrong API key 401, unknown robot / scene / model 404, oversized body 413, not ready, shutting down
or a full queue 503 (with Retry-After). Input never causes a 500: a 500 is a
failure of the service itself (an untyped exception from the planner, or anything that escaped
the app), logged with its traceback and answered with the request id to report, never
relabelled as a 4xx or 503.
"""
from __future__ import annotations

import asyncio
import hmac
import json
import logging
import re
import signal
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from importlib import metadata

import torch
import uvicorn
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from flowmp.models.budget import CostBoundError
from flowmp.models.resolve import PlanInputError
from flowmp.models.registry import NoModelError, UnknownModelError
from flowmp.models.robots import UnknownRobotError
from flowmp.models.scenes import SceneFormatError, UnknownSceneError

from .batching import PlanRunner
from .logs import REQUEST_ID, log_config
from .routers import catalog, health, models, plan
from .routers.deps import CLIENT_CLOSED, PlanFailed, QueueFull, ServiceNotReady, ServiceState
from .routers.metrics import Metrics
from .schemas import capped, error_body, internal_error_item, validation_items
from .settings import Settings, get_settings

log = logging.getLogger("flowmp.service")

DRAIN_LIMIT_BYTES = 64 << 20  # an oversized body is read and dropped up to this, so the client sees the 413
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")


def service_version() -> str:
    try:
        return metadata.version("flowmp")
    except metadata.PackageNotFoundError:  # not installed: imported from a bare source tree
        return "0+unknown"


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    state = ServiceState(settings=settings, version=service_version(), metrics=Metrics())

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        torch.set_num_threads(settings.resolved_torch_threads())
        from flowmp.models.panda_collision import set_coal_threads  # Pinocchio and Coal: as the models import them

        set_coal_threads(settings.coal_threads)
        state.loop = asyncio.get_running_loop()
        state.runner = PlanRunner(settings.max_concurrency, settings.max_batch, settings.batch_wait_ms, state.metrics)
        state.runner.start()
        state.executor = ThreadPoolExecutor(max_workers=state.runner.threads, thread_name_prefix="flowmp-plan")
        loading = asyncio.create_task(state.load(), name="flowmp-load-models")
        try:
            yield
        finally:
            if not loading.done():
                loading.cancel()
            state.draining = True
            if state.cancel_all():  # plans still in flight: each stops at its next check
                log.warning("stopping the plans still in flight")
            executor, state.executor = state.executor, None
            executor.shutdown(wait=False, cancel_futures=True)
            state.runner.close()

    app = FastAPI(
        title="FlowMP planning service",
        version=state.version,
        summary="Smooth, dynamically feasible, collision-free trajectories sampled from a learned motion field "
                "and verified with Coal and Ruckig.",
        lifespan=lifespan,
    )
    app.state.flowmp = state
    for router in (plan.router, models.router, catalog.router, health.router):
        app.include_router(router)
    _add_exception_handlers(app)
    app.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    if settings.api_key is not None:  # before the body is read: an unauthenticated body is never buffered
        app.add_middleware(ApiKeyMiddleware, key=settings.api_key.get_secret_value(), open_paths=open_paths(settings))
    app.add_middleware(RequestContextMiddleware, metrics=state.metrics)  # added last = outermost
    return app


# --- errors --------------------------------------------------------------------------------

def _request_id(request: Request) -> str | None:
    return request.scope.get("state", {}).get("request_id")


def _error(request: Request, status: int, items: list[dict], headers: dict | None = None) -> JSONResponse:
    return JSONResponse(error_body(items, _request_id(request)), status_code=status, headers=headers)


def _message(exc: BaseException) -> str:
    # KeyError subclasses (UnknownRobotError, ...) would print their message in quotes
    return str(exc.args[0]) if exc.args else type(exc).__name__


def _add_exception_handlers(app: FastAPI) -> None:
    async def validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        items = validation_items(list(exc.errors()))
        content_type = request.headers.get("content-type", "")
        if "json" not in content_type and any(i["field"] == "body" for i in items):
            for i in items:
                if i["field"] == "body":
                    i["reason"] += f" (the body must be a JSON object sent as application/json, got {content_type!r})"
        return _error(request, 422, capped(items))

    async def plan_input(request: Request, exc: PlanInputError) -> JSONResponse:
        return _error(request, 422, [{"field": exc.field, "reason": exc.reason, "type": "plan_input"}])

    async def scene_format(request: Request, exc: SceneFormatError) -> JSONResponse:
        return _error(request, 422, [{"field": "obstacles", "reason": _message(exc), "type": "scene_format"}])

    def not_found(field: str):
        async def handler(request: Request, exc: Exception) -> JSONResponse:
            return _error(request, 404, [{"field": field, "reason": _message(exc), "type": "not_found"}])
        return handler

    async def cost_bound(request: Request, exc: CostBoundError) -> JSONResponse:
        return _error(request, 422, [{"field": exc.field, "reason": exc.reason, "type": "cost_bound"}])

    async def not_ready(request: Request, exc: ServiceNotReady) -> JSONResponse:
        kind = "queue_full" if isinstance(exc, QueueFull) else "not_ready"
        return _error(request, 503, [{"field": None, "reason": _message(exc), "type": kind}],
                      headers={"Retry-After": "1"})

    async def plan_failed(request: Request, exc: PlanFailed) -> JSONResponse:
        retry = {"Retry-After": "1"} if exc.status_code == 503 else None
        return _error(request, exc.status_code, [{"field": None, "reason": _message(exc), "type": exc.kind}],
                      headers=retry)

    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        status = exc.status_code
        reason = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail, default=str)
        if status == 400:
            # FastAPI's 400 is a body it could not decode (e.g. not UTF-8): malformed input, 422
            # like any other body that is not JSON (ARCHITECTURE.md §7)
            status, reason = 422, f"{reason}: the body must be UTF-8 encoded JSON"
        return _error(request, status, [{"field": "body" if status in (400, 413) else None, "reason": reason,
                                         "type": "http"}], headers=getattr(exc, "headers", None))

    app.add_exception_handler(RequestValidationError, validation)
    app.add_exception_handler(PlanInputError, plan_input)
    app.add_exception_handler(SceneFormatError, scene_format)
    app.add_exception_handler(CostBoundError, cost_bound)
    app.add_exception_handler(UnknownRobotError, not_found("robot"))
    app.add_exception_handler(UnknownSceneError, not_found("scene"))
    app.add_exception_handler(UnknownModelError, not_found("model"))
    app.add_exception_handler(NoModelError, not_found("robot"))
    app.add_exception_handler(ServiceNotReady, not_ready)
    app.add_exception_handler(PlanFailed, plan_failed)
    app.add_exception_handler(StarletteHTTPException, http_error)


# --- ASGI middleware -----------------------------------------------------------------------

async def _send_json(send: Send, status: int, body: dict, headers: list[tuple[bytes, bytes]] = ()) -> None:
    payload = json.dumps(body, separators=(",", ":")).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode()),
                            *headers]})
    await send({"type": "http.response.body", "body": payload})


class RequestContextMiddleware:
    """Outermost: gives each request an id (X-Request-ID, echoed, or a fresh one), records its
    status and latency in the metrics, and turns any exception that escaped the app into a
    logged 500 whose body names the request id (when the answer has not started yet)."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        offered = headers.get(b"x-request-id", b"").decode("latin-1")
        request_id = offered if _REQUEST_ID.match(offered) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = request_id
        token = REQUEST_ID.set(request_id)  # the log lines of this request name it (service.logs)
        started = time.perf_counter()
        status = {"code": 0}

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                message = dict(message, headers=[*message.get("headers", []),
                                                 (b"x-request-id", request_id.encode())])
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            log.exception("request %s %s %s: unhandled error", request_id, scope.get("method"), scope.get("path"))
            if status["code"] == 0:
                status["code"] = 500
                await _send_json(send, 500, error_body([internal_error_item(request_id)], request_id),
                                 [(b"x-request-id", request_id.encode())])
        finally:
            self.metrics.observe_request(scope.get("method", ""), scope.get("path", ""), status["code"] or CLIENT_CLOSED,
                                         time.perf_counter() - started)
            REQUEST_ID.reset(token)


ALWAYS_OPEN = frozenset({"/health", "/ready"})  # the probes of an orchestrator carry no key
DOCS_PATHS = frozenset({"/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"})


def open_paths(settings: Settings) -> frozenset[str]:
    """The paths answered without the API key: the probes, and /metrics and the docs where the
    settings leave them open."""
    return (ALWAYS_OPEN | (frozenset() if settings.metrics_need_key else {"/metrics"})
            | (frozenset() if settings.docs_need_key else DOCS_PATHS))


def offered_key(headers: dict[bytes, bytes]) -> bytes | None:
    """The key of `Authorization: Bearer <key>` or `X-API-Key: <key>` (the first that is there)."""
    scheme, _, token = headers.get(b"authorization", b"").partition(b" ")
    if scheme.lower() == b"bearer" and token.strip():
        return token.strip()
    return headers.get(b"x-api-key") or None


class ApiKeyMiddleware:
    """401 for a request without the server's API key (FLOWMP_API_KEY), except on `open_paths`.
    The key is compared in constant time (hmac.compare_digest), so its bytes do not leak
    through the answer's timing."""

    def __init__(self, app: ASGIApp, key: str, open_paths: frozenset[str]):
        self.app = app
        self.key = key.encode()
        self.open_paths = open_paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in self.open_paths:
            await self.app(scope, receive, send)
            return
        offered = offered_key(dict(scope.get("headers") or []))
        if offered is not None and hmac.compare_digest(offered, self.key):
            await self.app(scope, receive, send)
            return
        reason = ("missing API key: send Authorization: Bearer <key> or X-API-Key: <key>" if offered is None
                  else "wrong API key")
        await _send_json(send, 401, error_body([{"field": "authorization", "reason": reason, "type": "unauthorized"}],
                                               scope.get("state", {}).get("request_id")),
                         [(b"www-authenticate", b'Bearer realm="flowmp"')])


class BodySizeLimitMiddleware:
    """413 for a body over `max_body_bytes`: at once when Content-Length says so, else when the
    streamed bytes pass the limit. The body is buffered (it is at most the limit) and replayed
    to the app; an oversized one is drained first (up to DRAIN_LIMIT_BYTES) so the client can
    read the answer instead of a reset connection."""

    def __init__(self, app: ASGIApp, max_body_bytes: int):
        self.app = app
        self.limit = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._reject(scope, receive, send, 0)
            return
        chunks, size, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # client went away
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            more = message.get("more_body", False)
            if size > self.limit:
                await self._reject(scope, receive, send, size if more else -1)
                return
            chunks.append(chunk)
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send, drained: int) -> None:
        while 0 <= drained < DRAIN_LIMIT_BYTES:
            message = await receive()
            if message["type"] != "http.request":
                return
            drained += len(message.get("body", b""))
            if not message.get("more_body", False):
                break
        request_id = scope.get("state", {}).get("request_id")
        await _send_json(send, 413, error_body(
            [{"field": "body", "reason": f"request body larger than {self.limit} bytes", "type": "too_large"}],
            request_id), [(b"connection", b"close")])


# --- running it ----------------------------------------------------------------------------

class _Server(uvicorn.Server):
    """uvicorn's server, drained on SIGTERM: /ready answers 503 at once, the plans in flight get
    the grace period (settings.shutdown_grace_s) to finish, and the process exits 0 (uvicorn
    would re-raise the signal after its shutdown, and a SIGTERM exit is not a clean one)."""

    def __init__(self, config: uvicorn.Config, state: ServiceState):
        super().__init__(config)
        self.state = state

    def handle_exit(self, sig: int, frame) -> None:
        if sig == signal.SIGTERM:
            self.should_exit = True  # not recorded as a captured signal: nothing is re-raised
        else:  # Ctrl+C: uvicorn's own (a second one forces the exit)
            super().handle_exit(sig, frame)
        loop = self.state.loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self.state.begin_drain, self.state.settings.shutdown_grace_s)


def serve(settings: Settings) -> None:
    """`flowmp serve`: the app on settings.host:settings.port until SIGTERM or Ctrl+C."""
    app = create_app(settings)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                            log_config=log_config(settings.log_level, settings.log_format),
                            timeout_graceful_shutdown=settings.shutdown_grace_s)
    _Server(config, app.state.flowmp).run()
