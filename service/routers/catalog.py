"""GET /robots and GET /scenes: what the service knows (ARCHITECTURE.md §7). Built off the event
loop (the first answer loads the Panda's collision model), from the loaded registry."""
from __future__ import annotations

import asyncio

from fastapi import APIRouter

from ..catalog import RobotsResponse, ScenesResponse, robots_response, scenes_response
from ..schemas import ErrorResponse
from .deps import State

router = APIRouter(tags=["discovery"])
_LOADING = {503: {"model": ErrorResponse, "description": "models still loading"}}


@router.get("/robots", response_model=RobotsResponse, summary="Robots: axes, bounds, limits, collision model",
            responses=_LOADING)
async def list_robots(state: State) -> RobotsResponse:
    return await asyncio.to_thread(robots_response, state.require_registry())


@router.get("/scenes", response_model=ScenesResponse, summary="Shipped scenes: obstacles and their models",
            responses=_LOADING)
async def list_scenes(state: State) -> ScenesResponse:
    return await asyncio.to_thread(scenes_response, state.require_registry())
