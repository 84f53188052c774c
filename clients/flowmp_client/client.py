"""`FlowMPClient` and `AsyncFlowMPClient`: twins with the same keyword-only methods
(`plan`, `health`, `models`, `close`, context managers). Request building, parsing and error
mapping live in `_protocol`; these classes add only the I/O. Errors: see `errors`."""
from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping, Sequence
from typing import Any, Union

import httpx

from . import __version__
from ._protocol import (DEFAULT_BASE_URL, RETRY_ERRORS, RetryPolicy, auth_headers, build_plan_body, parse_health,
                        parse_models, parse_plan, plan_timeout, retryable, transport_errors)
from .records import GoalPose, Health, ModelCard, PlanResult, WireObstacle

__all__ = ["FlowMPClient", "AsyncFlowMPClient", "DEFAULT_BASE_URL", "RetryPolicy"]

_HEADERS = {"user-agent": f"flowmp-client/{__version__}", "accept": "application/json"}

Obstacles = Sequence[Union[WireObstacle, Mapping[str, Any]]]  # obstacle helpers (Sphere, Box) or wire dicts


class FlowMPClient:
    """Blocking client.

    >>> with FlowMPClient("http://127.0.0.1:8000") as client:
    ...     result = client.plan(robot="point_mass_2d", start=[-0.9, -0.9], goal=[0.9, 0.9],
    ...                          obstacles=[Sphere([0.0, 0.0], 0.2)], num_trajectories=8, seed=0)
    ...     result.best.q  # (L, 2) numpy array

    `timeout` (seconds, None = wait forever) bounds every request; a plan with `timeout_s`
    waits at least that long plus a margin. `api_key` is sent as `Authorization: Bearer` (the
    server's FLOWMP_API_KEY). `retry` (a RetryPolicy; default 3 retries) sends a request again
    after a 502 / 503 / 504 (honouring Retry-After) or a connection that failed without an
    answer, with jittered waits; `RetryPolicy(retries=0)` turns it off. `transport` is httpx's
    seam (an ASGI transport in tests).
    """

    def __init__(self, base_url: str = DEFAULT_BASE_URL, *, timeout: float | None = 30.0,
                 api_key: str | None = None, retry: RetryPolicy | None = None,
                 transport: httpx.BaseTransport | None = None, headers: Mapping[str, str] | None = None):
        self.timeout = timeout
        self.retry = retry if retry is not None else RetryPolicy()
        self._http = httpx.Client(base_url=base_url, timeout=timeout, transport=transport,
                                  headers={**_HEADERS, **auth_headers(api_key), **(headers or {})})

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One call, sent again as `self.retry` allows."""
        attempt = 0
        while True:
            with transport_errors():
                try:
                    response = self._http.request(method, path, **kwargs)
                except RETRY_ERRORS:
                    wait = self.retry.delay(attempt, None)
                    if wait is None:
                        raise
                    response = None
            if response is not None:
                if not retryable(response):
                    return response
                wait = self.retry.delay(attempt, response)
                if wait is None:
                    return response
            time.sleep(wait)
            attempt += 1

    @property
    def base_url(self) -> str:
        return str(self._http.base_url)

    def plan(self, *, robot: str, start: Sequence[float], goal: Sequence[float] | None = None,
             goal_pose: GoalPose | Mapping[str, Any] | None = None, obstacles: Obstacles | None = None,
             scene: str | None = None, model: str | None = None, num_trajectories: int | None = None,
             length: int | None = None, steps: int | None = None, solver: str | None = None,
             guidance: Mapping[str, float] | None = None, limits: Mapping[str, Any] | None = None,
             polish_iterations: int | None = None, duration: float | None = None, seed: int | None = None,
             return_mode: str | None = None, return_: str | None = None,
             timeout_s: float | None = None, min_valid: int | None = None,
             fallback: str | None = None, ranking: Mapping[str, float] | None = None) -> PlanResult:
        """POST /plan to `goal` (a configuration) or `goal_pose` (the Panda's hand: a GoalPose or its
        dict). Arrays may be numpy. Options left None take the service's defaults (ARCHITECTURE.md §7)."""
        body = build_plan_body(robot=robot, start=start, goal=goal, goal_pose=goal_pose, obstacles=obstacles,
                               scene=scene, model=model, num_trajectories=num_trajectories, length=length,
                               steps=steps, solver=solver, guidance=guidance, limits=limits,
                               polish_iterations=polish_iterations, duration=duration, seed=seed,
                               return_mode=return_mode, return_=return_, timeout_s=timeout_s, min_valid=min_valid,
                               fallback=fallback, ranking=ranking)
        response = self._send("POST", "/plan", json=body, timeout=plan_timeout(self.timeout, timeout_s))
        return parse_plan(response)

    def health(self) -> Health:
        """GET /health (answered even while the models load: see `Health.ready`)."""
        return parse_health(self._send("GET", "/health"))

    def models(self) -> list[ModelCard]:
        """GET /models: the loaded checkpoints' cards."""
        return parse_models(self._send("GET", "/models"))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "FlowMPClient":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class AsyncFlowMPClient:
    """The asyncio twin of `FlowMPClient`: same arguments, same methods, awaited."""

    def __init__(self, base_url: str = DEFAULT_BASE_URL, *, timeout: float | None = 30.0,
                 api_key: str | None = None, retry: RetryPolicy | None = None,
                 transport: httpx.AsyncBaseTransport | None = None, headers: Mapping[str, str] | None = None):
        self.timeout = timeout
        self.retry = retry if retry is not None else RetryPolicy()
        self._http = httpx.AsyncClient(base_url=base_url, timeout=timeout, transport=transport,
                                       headers={**_HEADERS, **auth_headers(api_key), **(headers or {})})

    async def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One call, sent again as `self.retry` allows."""
        attempt = 0
        while True:
            with transport_errors():
                try:
                    response = await self._http.request(method, path, **kwargs)
                except RETRY_ERRORS:
                    wait = self.retry.delay(attempt, None)
                    if wait is None:
                        raise
                    response = None
            if response is not None:
                if not retryable(response):
                    return response
                wait = self.retry.delay(attempt, response)
                if wait is None:
                    return response
            await asyncio.sleep(wait)
            attempt += 1

    @property
    def base_url(self) -> str:
        return str(self._http.base_url)

    async def plan(self, *, robot: str, start: Sequence[float], goal: Sequence[float] | None = None,
                   goal_pose: GoalPose | Mapping[str, Any] | None = None, obstacles: Obstacles | None = None,
                   scene: str | None = None, model: str | None = None,
                   num_trajectories: int | None = None, length: int | None = None, steps: int | None = None,
                   solver: str | None = None, guidance: Mapping[str, float] | None = None,
                   limits: Mapping[str, Any] | None = None, polish_iterations: int | None = None,
                   duration: float | None = None, seed: int | None = None, return_mode: str | None = None,
                   return_: str | None = None, timeout_s: float | None = None, min_valid: int | None = None,
                   fallback: str | None = None, ranking: Mapping[str, float] | None = None) -> PlanResult:
        """POST /plan to `goal` (a configuration) or `goal_pose` (the Panda's hand: a GoalPose or its
        dict). Arrays may be numpy. Options left None take the service's defaults (ARCHITECTURE.md §7)."""
        body = build_plan_body(robot=robot, start=start, goal=goal, goal_pose=goal_pose, obstacles=obstacles,
                               scene=scene, model=model, num_trajectories=num_trajectories, length=length,
                               steps=steps, solver=solver, guidance=guidance, limits=limits,
                               polish_iterations=polish_iterations, duration=duration, seed=seed,
                               return_mode=return_mode, return_=return_, timeout_s=timeout_s, min_valid=min_valid,
                               fallback=fallback, ranking=ranking)
        response = await self._send("POST", "/plan", json=body, timeout=plan_timeout(self.timeout, timeout_s))
        return parse_plan(response)

    async def health(self) -> Health:
        """GET /health (answered even while the models load: see `Health.ready`)."""
        return parse_health(await self._send("GET", "/health"))

    async def models(self) -> list[ModelCard]:
        """GET /models: the loaded checkpoints' cards."""
        return parse_models(await self._send("GET", "/models"))

    async def close(self) -> None:
        await self._http.aclose()

    aclose = close

    async def __aenter__(self) -> "AsyncFlowMPClient":
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()
