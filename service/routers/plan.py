"""POST /plan: pick the model, resolve the request against it (the one validation, answering
422 / 404 before anything is queued), run the planner on the bounded pool, map the result.
Bad input is a typed exception that the app's handlers turn into its 4xx answer; any other
exception from the planner (running out of memory included) is a failure of the service: logged
with its traceback and answered 500 with the request id (ARCHITECTURE.md §7)."""
from __future__ import annotations

import asyncio
import logging
import time

import torch
from fastapi import APIRouter, Response

from flowmp.models.planner import model_info
from flowmp.models.registry import NoModelError, UnknownModelError
from flowmp.models.resolve import PlanInputError, resolve_request
from flowmp.models.robots import UnknownRobotError
from flowmp.models.scenes import SceneFormatError, UnknownSceneError

from ..schemas import (ErrorResponse, PlanRequestIn, PlanResponse, internal_error_item, plan_response,
                       timed_out_result, to_plan_request)
from .deps import PlanFailed, RequestId, ServiceNotReady, State

log = logging.getLogger("flowmp.service")
router = APIRouter(tags=["plan"])

_ERRORS = {
    404: {"model": ErrorResponse, "description": "unknown robot, scene or model"},
    413: {"model": ErrorResponse, "description": "request body too large"},
    422: {"model": ErrorResponse, "description": "malformed input: the field and the reason"},
    500: {"model": ErrorResponse, "description": "a failure of the service, logged under the answer's request_id"},
    503: {"model": ErrorResponse, "description": "the service is not ready or its queue is full (Retry-After)"},
}


@router.post("/plan", response_model=PlanResponse, responses=_ERRORS, summary="Plan trajectories")
async def plan_endpoint(body: PlanRequestIn, state: State, request_id: RequestId) -> Response:
    registry = state.require_registry()
    validating = time.perf_counter()
    request = to_plan_request(body)
    model = registry.select(request.robot, request.scene, request.model)  # 404s
    resolved = resolve_request(request, model)  # 422s / 404s
    started = time.perf_counter()
    try:
        result = await state.run_plan(resolved, body.timeout_s)
    except asyncio.TimeoutError:
        result = timed_out_result(model_info(model), (time.perf_counter() - started) * 1e3)
    except (PlanInputError, SceneFormatError, UnknownRobotError, UnknownSceneError, UnknownModelError, NoModelError,
            ServiceNotReady):
        raise  # typed: the app's handlers answer 422 / 404 / 503
    except (MemoryError, torch.cuda.OutOfMemoryError) as exc:
        # within the cost bound a plan fits in memory: running out is the service's failure (its
        # bound or its sizing), not a reason for the client to retry the same request
        log.exception("request %s: out of memory", request_id)
        raise PlanFailed(f"out of memory while planning ({type(exc).__name__}), logged as request {request_id}; "
                         "please report it", 500, "out_of_memory") from exc
    except Exception as exc:  # not the request's fault: a 500 that names the logged request
        log.exception("request %s: the planner failed", request_id)
        raise PlanFailed(internal_error_item(request_id)["reason"], 500, "internal") from exc
    serialising = time.perf_counter()
    payload = plan_response(result, request_id).model_dump_json()
    done = time.perf_counter()
    state.metrics.observe_plan(result.status.value, result.timing_ms,
                               validation_ms=(started - validating) * 1e3, serialisation_ms=(done - serialising) * 1e3)
    return Response(payload, media_type="application/json")

