"""POST /plan: pick the model, resolve the request against it (the one validation, answering
422 / 404 before anything is queued), check its cost against the server's bounds (422 naming
the bound), run the planner on the bounded pool under its deadline, map the result.
Bad input is a typed exception that the app's handlers turn into its 4xx answer; any other
exception from the planner (running out of memory included) is a failure of the service: logged
with its traceback and answered 500 with the request id (ARCHITECTURE.md §7). A client that goes
away cancels its plan; the answer is written off the event loop."""
from __future__ import annotations

import asyncio
import logging
import threading
import time

import torch
from fastapi import APIRouter, Request, Response

from flowmp.models.budget import Deadline
from flowmp.models.planner import model_info
from flowmp.models.registry import NoModelError, UnknownModelError
from flowmp.models.resolve import PlanInputError, request_cost, resolve_request
from flowmp.models.robots import UnknownRobotError
from flowmp.models.scenes import SceneFormatError, UnknownSceneError

from ..moveit import moveit_field
from ..schemas import (ErrorResponse, PlanRequestIn, PlanResponse, internal_error_item, plan_payload,
                       timed_out_result, to_plan_request)
from ..settings import BOUND_SETTINGS
from .deps import CLIENT_CLOSED, PlanFailed, RequestId, SafetyNetExpired, ServiceNotReady, State

log = logging.getLogger("flowmp.service")
router = APIRouter(tags=["plan"])

_ERRORS = {
    401: {"model": ErrorResponse, "description": "missing or wrong API key (when the server has one)"},
    404: {"model": ErrorResponse, "description": "unknown robot, scene or model"},
    413: {"model": ErrorResponse, "description": "request body too large"},
    422: {"model": ErrorResponse, "description": "malformed input, or work over a server bound: the field and the "
                                                 "reason"},
    500: {"model": ErrorResponse, "description": "a failure of the service, logged under the answer's request_id"},
    503: {"model": ErrorResponse, "description": "the service is not ready, shutting down, or its queue is full "
                                                 "(Retry-After)"},
}


async def _client_gone(request: Request) -> None:
    """Returns once the client has disconnected (the body is read by now: what follows is
    http.disconnect)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


@router.post("/plan", response_model=PlanResponse, responses=_ERRORS, summary="Plan trajectories")
async def plan_endpoint(body: PlanRequestIn, state: State, request_id: RequestId, http: Request) -> Response:
    registry = state.require_registry()
    settings = state.settings
    validating = time.perf_counter()
    request = to_plan_request(body)
    # request.timeout_s: timeout_s, or MoveIt's allowed_planning_time (service.moveit)
    if request.timeout_s is not None and request.timeout_s > settings.max_timeout_s:
        field = "timeout_s" if body.timeout_s is not None else "allowed_planning_time"
        raise PlanInputError(field, f"must be <= {settings.max_timeout_s:g} s on this server "
                                    f"(FLOWMP_MAX_TIMEOUT_S), got {request.timeout_s:g}")
    model = registry.select(request.robot, request.scene, request.model)  # 404s
    timeout_s = request.timeout_s if request.timeout_s is not None else settings.default_timeout_s
    try:
        resolved = resolve_request(request, model, Deadline.after(timeout_s, threading.Event()))  # 422s / 404s
    except PlanInputError as exc:  # a limit's scale the client gave by its MoveIt name is named so
        raise PlanInputError(moveit_field(body, exc.field), exc.reason) from exc
    request_cost(resolved).check(settings.work_limits(), BOUND_SETTINGS)  # 422 naming the bound
    started = time.perf_counter()
    try:
        result = await state.run_plan(resolved, lambda: _client_gone(http))
    except SafetyNetExpired:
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
    if result is None:  # the client went away and its plan was cancelled: nobody to answer
        return Response(status_code=CLIENT_CLOSED)
    serialising = time.perf_counter()
    payload = await asyncio.to_thread(plan_payload, result, request_id)  # a large answer: not on the event loop
    done = time.perf_counter()
    state.metrics.observe_plan(result.status.value, result.timing_ms,
                               validation_ms=(started - validating) * 1e3, serialisation_ms=(done - serialising) * 1e3)
    return Response(payload, media_type="application/json")
