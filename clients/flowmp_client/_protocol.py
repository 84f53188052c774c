"""What the sync and async clients share: building the JSON of a plan request, choosing the
per-request timeout, parsing answers, and mapping HTTP statuses and httpx failures onto the
client's exceptions. The clients themselves only do I/O."""
from __future__ import annotations

import math
import random
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

import httpx
import numpy as np
from pydantic import ValidationError

from .errors import (APIError, FlowMPTimeout, NotFoundError, PayloadTooLargeError, ProtocolError, RejectedError,
                     ServerError, ServiceUnavailableError, TransportError, UnauthorizedError)
from .records import GoalPose, Health, ModelCard, PlanResult, RobotInfo, SceneInfo, WireObstacle

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
TIMEOUT_MARGIN_S = 5.0  # the HTTP timeout of a plan with timeout_s waits this much longer than the service
RETURN_MODES = ("valid", "all", "best")


def _jsonable(value: Any, name: str) -> Any:
    """numpy arrays and scalars, tuples -> plain JSON values; non-finite floats are refused."""
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), name)
    if isinstance(value, np.generic):
        return _jsonable(value.item(), name)
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{name}: values must be finite, got {value}")
        return value
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, f"{name}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{name}[{i}]") for i, v in enumerate(value)]
    raise TypeError(f"{name}: cannot send {type(value).__name__} as JSON")


def _obstacle(o: Any, i: int) -> dict[str, Any]:
    if isinstance(o, WireObstacle):  # the obstacle helpers of records (Sphere, Box, Cylinder, ...)
        o = o.to_dict()
    if not isinstance(o, Mapping):
        raise TypeError(f"obstacles[{i}]: expected an obstacle helper (Sphere, Box, Cylinder) or a dict, "
                        f"got {type(o).__name__}")
    return _jsonable(o, f"obstacles[{i}]")


def _goal_pose(pose: Any) -> dict[str, Any]:
    if isinstance(pose, GoalPose):
        pose = pose.to_dict()
    if not isinstance(pose, Mapping):
        raise TypeError(f"goal_pose: expected a GoalPose or a dict, got {type(pose).__name__}")
    return _jsonable(pose, "goal_pose")


def build_plan_body(*, robot: str, start: Sequence[float], goal: Sequence[float] | None = None,
                    goal_pose: GoalPose | Mapping[str, Any] | None = None, obstacles: Sequence[Any] | None = None,
                    scene: str | None = None, model: str | None = None,
                    num_trajectories: int | None = None, length: int | None = None, steps: int | None = None,
                    solver: str | None = None, guidance: Mapping[str, float] | None = None,
                    limits: Mapping[str, Any] | None = None, polish_iterations: int | None = None,
                    duration: float | None = None, seed: int | None = None, return_mode: str | None = None,
                    return_: str | None = None, timeout_s: float | None = None, min_valid: int | None = None,
                    fallback: str | None = None, ranking: Mapping[str, float] | None = None,
                    dt: float | None = None, max_velocity_scaling_factor: float | None = None,
                    max_acceleration_scaling_factor: float | None = None,
                    allowed_planning_time: float | None = None) -> dict[str, Any]:
    """The POST /plan body (ARCHITECTURE.md §7). Options left None are omitted: the service's (or the
    model card's) defaults apply. `return_mode` and `return_` both name the wire's "return".
    `goal` (a configuration) or `goal_pose` (the Panda's hand: a GoalPose or its dict), one of them.
    Arrays (start, goal, obstacles, goal_pose) may be numpy. `dt` (s) asks for waypoints at a
    fixed rate instead of `length`; the MoveIt names (`max_velocity_scaling_factor`, ...) are
    sent as such and stand for limits.velocity_scale, limits.acceleration_scale, timeout_s."""
    if return_ is not None and return_mode is not None and return_ != return_mode:
        raise ValueError(f"return_={return_!r} and return_mode={return_mode!r} disagree")
    mode = return_mode if return_mode is not None else return_
    if mode is not None and getattr(mode, "value", mode) not in RETURN_MODES:
        raise ValueError(f"return mode must be one of {RETURN_MODES}, got {mode!r}")
    body: dict[str, Any] = {"robot": robot, "start": _jsonable(start, "start")}
    if goal is not None:  # the service answers a request with neither, or both, with its 422
        body["goal"] = _jsonable(goal, "goal")
    if goal_pose is not None:
        body["goal_pose"] = _goal_pose(goal_pose)
    options = {"scene": scene, "model": model, "num_trajectories": num_trajectories, "length": length,
               "steps": steps, "solver": getattr(solver, "value", solver), "guidance": guidance, "limits": limits,
               "polish_iterations": polish_iterations, "duration": duration, "seed": seed,
               "return": getattr(mode, "value", mode), "timeout_s": timeout_s, "min_valid": min_valid,
               "fallback": fallback, "ranking": ranking, "dt": dt,
               "max_velocity_scaling_factor": max_velocity_scaling_factor,
               "max_acceleration_scaling_factor": max_acceleration_scaling_factor,
               "allowed_planning_time": allowed_planning_time}
    body.update({k: _jsonable(v, k) for k, v in options.items() if v is not None})
    if obstacles is not None:
        body["obstacles"] = [_obstacle(o, i) for i, o in enumerate(obstacles)]
    return body


def auth_headers(api_key: str | None) -> dict[str, str]:
    """The header that carries the service's API key (FLOWMP_API_KEY on the server)."""
    return {} if api_key is None else {"authorization": f"Bearer {api_key}"}


# answers that say "not now, maybe elsewhere or later": a full queue or a replica that is not
# ready (503), and a proxy whose upstream failed (502, 504)
RETRY_STATUSES = frozenset({502, 503, 504})
# failures where the request got no answer and can be sent again: every call of the service is
# free of side effects (a plan only computes), so this is safe even after the body went out
RETRY_ERRORS = (httpx.ConnectError, httpx.ConnectTimeout, httpx.RemoteProtocolError, httpx.ReadError,
                httpx.WriteError)


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded, jittered retries. `retries` more attempts after the first; each waits the
    answer's Retry-After (plus up to `backoff_s` of jitter) or, without one, `backoff_s` x 2^k
    times a random factor in [0.5, 1.5); no wait longer than `max_wait_s` (a longer Retry-After
    ends the retries: the error is raised)."""

    retries: int = 3
    backoff_s: float = 0.2
    max_wait_s: float = 10.0

    def __post_init__(self):
        if self.retries < 0 or self.backoff_s < 0 or self.max_wait_s < 0:
            raise ValueError(f"retries, backoff_s and max_wait_s must be >= 0, got {self}")

    def delay(self, attempt: int, response: httpx.Response | None, rng: random.Random | None = None) -> float | None:
        """Seconds to wait before attempt `attempt` + 1 (attempt 0 is the first), or None to stop.
        `response` is the retryable answer, or None after a transport failure."""
        if attempt >= self.retries:
            return None
        rng = rng or _JITTER
        retry_after = _retry_after(response) if response is not None else None
        if retry_after is not None:
            wait = retry_after + rng.uniform(0.0, self.backoff_s)
        else:
            wait = self.backoff_s * 2 ** attempt * rng.uniform(0.5, 1.5)
        return wait if wait <= self.max_wait_s else None


NO_RETRIES = RetryPolicy(retries=0)
_JITTER = random.Random()  # its own stream: a caller's random.seed() does not synchronise clients


def _retry_after(response: httpx.Response) -> float | None:
    """Retry-After in seconds (RFC 9110 allows an HTTP date too: that is read as no hint)."""
    value = response.headers.get("retry-after", "").strip()
    try:
        seconds = float(value)
    except ValueError:
        return None
    return seconds if math.isfinite(seconds) and seconds >= 0 else None


def retryable(response: httpx.Response) -> bool:
    return response.status_code in RETRY_STATUSES


def plan_timeout(client_timeout: float | None, timeout_s: float | None) -> float | None:
    """The HTTP timeout of one plan: the client's, stretched to outlast the service's own deadline."""
    if client_timeout is None or timeout_s is None:
        return client_timeout
    return max(client_timeout, float(timeout_s) + TIMEOUT_MARGIN_S)


@contextmanager
def transport_errors() -> Iterator[None]:
    """httpx failures without an HTTP answer -> TransportError / FlowMPTimeout."""
    try:
        yield
    except httpx.TimeoutException as exc:
        raise FlowMPTimeout(f"no answer in time: {exc}") from exc
    except httpx.RequestError as exc:
        try:
            url = str(exc.request.url)
        except RuntimeError:  # raised without a request attached
            url = "the service"
        raise TransportError(f"cannot reach {url}: {type(exc).__name__}: {exc}") from exc


_BY_STATUS: dict[int, type[APIError]] = {400: RejectedError, 422: RejectedError, 401: UnauthorizedError,
                                         404: NotFoundError,
                                         413: PayloadTooLargeError, 500: ServerError, 503: ServiceUnavailableError}


def error_for(response: httpx.Response) -> APIError:
    """The exception for an error answer; understands the service's {"detail": [...]} shape,
    FastAPI's {"detail": "..."} and plain text (e.g. from a proxy)."""
    status = response.status_code
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else APIError)
    details: list[dict[str, Any]] = []
    request_id = response.headers.get("x-request-id")
    reason = response.reason_phrase or f"HTTP {status}"
    try:
        payload = response.json()
    except ValueError:
        payload = None
        text = response.text.strip()
        if text:
            reason = text[:500]
    if isinstance(payload, Mapping):
        request_id = payload.get("request_id") or request_id
        detail = payload.get("detail")
        if isinstance(detail, str):
            reason = detail
        elif isinstance(detail, list):
            details = [d if isinstance(d, dict) else {"reason": str(d)} for d in detail]
    field = None
    if details:
        first = details[0]
        field = first.get("field")
        reason = str(first.get("reason") or first.get("msg") or reason)
    return cls(status, reason, field=field, details=details, request_id=request_id)


def _json(response: httpx.Response) -> Any:
    if response.status_code >= 400:
        raise error_for(response)
    try:
        return response.json()
    except ValueError as exc:
        raise ProtocolError(f"HTTP {response.status_code} answer is not JSON: {response.text[:200]!r}") from exc


def _parse(model, payload: Any, what: str):
    try:
        return model.model_validate(payload)
    except ValidationError as exc:
        raise ProtocolError(f"{what} does not follow the contract: {exc}") from exc


def parse_plan(response: httpx.Response) -> PlanResult:
    """The plan answer, parsed and validated from its bytes in one pass (pydantic's JSON parser:
    json.loads and then validating the Python objects took 29 ms for a Panda answer of 25 x 64
    waypoints, this 10)."""
    if response.status_code >= 400:
        raise error_for(response)
    try:
        return PlanResult.model_validate_json(response.content)
    except ValidationError as exc:
        if any(e.get("type") == "json_invalid" for e in exc.errors()):
            raise ProtocolError(f"HTTP {response.status_code} answer is not JSON: {response.text[:200]!r}") from exc
        raise ProtocolError(f"the plan answer does not follow the contract: {exc}") from exc


def parse_health(response: httpx.Response) -> Health:
    return _parse(Health, _json(response), "the health answer")


def _listed(response: httpx.Response, key: str, record, what: str) -> list:
    payload = _json(response)
    items = payload.get(key) if isinstance(payload, Mapping) else payload
    if not isinstance(items, list):
        raise ProtocolError(f"the {key} answer has no list of {key}")
    return [_parse(record, item, what) for item in items]


def parse_models(response: httpx.Response) -> list[ModelCard]:
    return _listed(response, "models", ModelCard, "a model card")


def parse_robots(response: httpx.Response) -> list[RobotInfo]:
    return _listed(response, "robots", RobotInfo, "a robot")


def parse_scenes(response: httpx.Response) -> list[SceneInfo]:
    return _listed(response, "scenes", SceneInfo, "a scene")
