"""GET /health and GET /metrics: answered on the event loop, never queued behind plans."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from ..schemas import HealthResponse
from .deps import State
from .metrics import CONTENT_TYPE

router = APIRouter(tags=["service"])


@router.get("/health", response_model=HealthResponse, summary="Liveness and readiness")
async def health(state: State) -> HealthResponse:
    """Always 200 while the process serves HTTP. `status` is "degraded" while the models load,
    when a checkpoint failed to load or warm up, or when none is loaded; `ready` says whether
    POST /plan is open."""
    models = sorted(state.registry.models) if state.registry is not None else []
    errors = list(state.errors) + (["loading models"] if state.loading else [])
    return HealthResponse(status=state.health_status(), device=state.device, models=models,
                          version=state.version, ready=state.ready, errors=errors)


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
async def metrics(state: State) -> PlainTextResponse:
    loaded = len(state.registry.models) if state.registry is not None else 0
    return PlainTextResponse(state.metrics.render(loaded, state.ready), media_type=CONTENT_TYPE)
