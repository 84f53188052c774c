"""GET /health (liveness), GET /ready (readiness) and GET /metrics: answered on the event loop,
never queued behind plans."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from ..schemas import ErrorResponse, HealthResponse, ReadyResponse
from .deps import ServiceNotReady, State
from .metrics import CONTENT_TYPE

router = APIRouter(tags=["service"])


@router.get("/health", response_model=HealthResponse, summary="Liveness")
async def health(state: State) -> HealthResponse:
    """Always 200 while the process serves HTTP (the liveness probe; readiness is GET /ready). `status` is "degraded" while the models load,
    when a checkpoint failed to load or warm up, or when none is loaded; `ready` says whether
    POST /plan is open."""
    models = sorted(state.registry.models) if state.registry is not None else []
    errors = list(state.errors) + (["loading models"] if state.loading else [])
    return HealthResponse(status=state.health_status(), device=state.device, models=models,
                          version=state.version, ready=state.ready, errors=errors)


@router.get("/ready", response_model=ReadyResponse, summary="Readiness",
            responses={503: {"model": ErrorResponse, "description": "loading, no model, or shutting down (Retry-After)"}})
async def ready(state: State) -> ReadyResponse:
    """200 only when POST /plan is open with at least one model; 503 before and during loading,
    without any model, and once shutdown has begun (the readiness probe of an orchestrator)."""
    reason = state.not_ready_reason()
    if reason is not None:
        raise ServiceNotReady(reason)
    return ReadyResponse(ready=True, models=sorted(state.registry.models))


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
async def metrics(state: State) -> PlainTextResponse:
    loaded = len(state.registry.models) if state.registry is not None else 0
    return PlainTextResponse(state.metrics.render(loaded, state.ready), media_type=CONTENT_TYPE)
