"""`FlowMPClient` and `AsyncFlowMPClient`: twins with the same keyword-only methods
(`plan`, `health`, `models`, `robots`, `scenes`, `close`, context managers). Request building, parsing and error
mapping live in `_protocol`; these classes add only the I/O. Errors: see `errors`."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Union

import httpx

from . import __version__
from ._protocol import (DEFAULT_BASE_URL, build_plan_body, parse_health, parse_models, parse_plan, parse_robots,
                        parse_scenes, plan_timeout, transport_errors)
from .records import GoalPose, Health, ModelCard, PlanResult, RobotInfo, SceneInfo, WireObstacle

__all__ = ["FlowMPClient", "AsyncFlowMPClient", "DEFAULT_BASE_URL"]

_HEADERS = {"user-agent": f"flowmp-client/{__version__}", "accept": "application/json"}

Obstacles = Sequence[Union[WireObstacle, Mapping[str, Any]]]  # obstacle helpers (Sphere, Box) or wire dicts


class FlowMPClient:
    """Blocking client.

    >>> with FlowMPClient("http://127.0.0.1:8000") as client:
    ...     result = client.plan(robot="point_mass_2d", start=[-0.9, -0.9], goal=[0.9, 0.9],
    ...                          obstacles=[Sphere([0.0, 0.0], 0.2)], num_trajectories=8, seed=0)
    ...     result.best.q  # (L, 2) numpy array

    `timeout` (seconds, None = wait forever) bounds every request; a plan with `timeout_s`
    waits at least that long plus a margin. `transport` is httpx's seam (e.g. a
    `httpx.HTTPTransport(retries=2)` or an ASGI transport in tests).
    """

    def __init__(self, base_url: str = DEFAULT_BASE_URL, *, timeout: float | None = 30.0,
                 transport: httpx.BaseTransport | None = None, headers: Mapping[str, str] | None = None):
        self.timeout = timeout
        self._http = httpx.Client(base_url=base_url, timeout=timeout, transport=transport,
                                  headers={**_HEADERS, **(headers or {})})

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
             fallback: str | None = None, ranking: Mapping[str, float] | None = None,
             dt: float | None = None, max_velocity_scaling_factor: float | None = None,
             max_acceleration_scaling_factor: float | None = None,
             allowed_planning_time: float | None = None) -> PlanResult:
        """POST /plan to `goal` (a configuration) or `goal_pose` (the Panda's hand: a GoalPose or its
        dict). Arrays may be numpy. Options left None take the service's defaults (ARCHITECTURE.md §7);
        `dt` asks for a fixed output rate (s), the MoveIt names stand for limits and timeout_s."""
        body = build_plan_body(robot=robot, start=start, goal=goal, goal_pose=goal_pose, obstacles=obstacles,
                               scene=scene, model=model, num_trajectories=num_trajectories, length=length,
                               steps=steps, solver=solver, guidance=guidance, limits=limits,
                               polish_iterations=polish_iterations, duration=duration, seed=seed,
                               return_mode=return_mode, return_=return_, timeout_s=timeout_s, min_valid=min_valid,
                               fallback=fallback, ranking=ranking, dt=dt,
                               max_velocity_scaling_factor=max_velocity_scaling_factor,
                               max_acceleration_scaling_factor=max_acceleration_scaling_factor,
                               allowed_planning_time=allowed_planning_time)
        deadline = timeout_s if timeout_s is not None else allowed_planning_time
        with transport_errors():
            response = self._http.post("/plan", json=body, timeout=plan_timeout(self.timeout, deadline))
        return parse_plan(response)

    def health(self) -> Health:
        """GET /health (answered even while the models load: see `Health.ready`)."""
        with transport_errors():
            response = self._http.get("/health")
        return parse_health(response)

    def models(self) -> list[ModelCard]:
        """GET /models: the loaded checkpoints' cards."""
        with transport_errors():
            response = self._http.get("/models")
        return parse_models(response)

    def robots(self) -> list[RobotInfo]:
        """GET /robots: every robot's axes, bounds, default limits, collision model and models."""
        with transport_errors():
            response = self._http.get("/robots")
        return parse_robots(response)

    def scenes(self) -> list[SceneInfo]:
        """GET /scenes: the shipped scenes, their obstacles and the models trained in them."""
        with transport_errors():
            response = self._http.get("/scenes")
        return parse_scenes(response)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "FlowMPClient":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class AsyncFlowMPClient:
    """The asyncio twin of `FlowMPClient`: same arguments, same methods, awaited."""

    def __init__(self, base_url: str = DEFAULT_BASE_URL, *, timeout: float | None = 30.0,
                 transport: httpx.AsyncBaseTransport | None = None, headers: Mapping[str, str] | None = None):
        self.timeout = timeout
        self._http = httpx.AsyncClient(base_url=base_url, timeout=timeout, transport=transport,
                                       headers={**_HEADERS, **(headers or {})})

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
                   fallback: str | None = None, ranking: Mapping[str, float] | None = None,
                   dt: float | None = None, max_velocity_scaling_factor: float | None = None,
                   max_acceleration_scaling_factor: float | None = None,
                   allowed_planning_time: float | None = None) -> PlanResult:
        """POST /plan to `goal` (a configuration) or `goal_pose` (the Panda's hand: a GoalPose or its
        dict). Arrays may be numpy. Options left None take the service's defaults (ARCHITECTURE.md §7);
        `dt` asks for a fixed output rate (s), the MoveIt names stand for limits and timeout_s."""
        body = build_plan_body(robot=robot, start=start, goal=goal, goal_pose=goal_pose, obstacles=obstacles,
                               scene=scene, model=model, num_trajectories=num_trajectories, length=length,
                               steps=steps, solver=solver, guidance=guidance, limits=limits,
                               polish_iterations=polish_iterations, duration=duration, seed=seed,
                               return_mode=return_mode, return_=return_, timeout_s=timeout_s, min_valid=min_valid,
                               fallback=fallback, ranking=ranking, dt=dt,
                               max_velocity_scaling_factor=max_velocity_scaling_factor,
                               max_acceleration_scaling_factor=max_acceleration_scaling_factor,
                               allowed_planning_time=allowed_planning_time)
        deadline = timeout_s if timeout_s is not None else allowed_planning_time
        with transport_errors():
            response = await self._http.post("/plan", json=body, timeout=plan_timeout(self.timeout, deadline))
        return parse_plan(response)

    async def health(self) -> Health:
        """GET /health (answered even while the models load: see `Health.ready`)."""
        with transport_errors():
            response = await self._http.get("/health")
        return parse_health(response)

    async def models(self) -> list[ModelCard]:
        """GET /models: the loaded checkpoints' cards."""
        with transport_errors():
            response = await self._http.get("/models")
        return parse_models(response)

    async def robots(self) -> list[RobotInfo]:
        """GET /robots: every robot's axes, bounds, default limits, collision model and models."""
        with transport_errors():
            response = await self._http.get("/robots")
        return parse_robots(response)

    async def scenes(self) -> list[SceneInfo]:
        """GET /scenes: the shipped scenes, their obstacles and the models trained in them."""
        with transport_errors():
            response = await self._http.get("/scenes")
        return parse_scenes(response)

    async def close(self) -> None:
        await self._http.aclose()

    aclose = close

    async def __aenter__(self) -> "AsyncFlowMPClient":
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()
