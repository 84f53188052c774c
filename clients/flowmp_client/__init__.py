"""flowmp-client: a light HTTP client for the FlowMP planning service (httpx + pydantic +
numpy; never torch, and nothing from the service's own packages).

    from flowmp_client import FlowMPClient, Sphere

    with FlowMPClient("http://127.0.0.1:8000") as client:
        result = client.plan(robot="point_mass_2d", start=[-0.9, -0.9], goal=[0.9, 0.9],
                             obstacles=[Sphere([0.0, 0.0], 0.2)], seed=0)
        if result.succeeded:
            q = result.best.q          # (L, 2) positions, numpy
            t = result.best.t          # (L,) seconds

`AsyncFlowMPClient` is the asyncio twin. `obstacles_from_planning_scene` turns a MoveIt
PlanningScene (a dict from YAML or JSON) into obstacles. The exception tree is documented in
`flowmp_client.errors`.
"""
from __future__ import annotations

__version__ = "0.1.0"

from ._protocol import DEFAULT_BASE_URL, RetryPolicy, build_plan_body  # noqa: E402
from .client import AsyncFlowMPClient, FlowMPClient  # noqa: E402
from .errors import (APIError, FlowMPError, FlowMPTimeout, NotFoundError, PayloadTooLargeError,  # noqa: E402
                     ProtocolError, RejectedError, ServerError, ServiceUnavailableError, TransportError,
                     UnauthorizedError)
from .planning_scene import obstacles_from_planning_scene  # noqa: E402
from . import records  # noqa: E402
from .records import *  # noqa: E402,F401,F403 - the obstacle helpers and answer records, as records.__all__ lists them

__all__ = [
    "__version__", "DEFAULT_BASE_URL",
    "FlowMPClient", "AsyncFlowMPClient", "RetryPolicy", "build_plan_body", "obstacles_from_planning_scene",
    *records.__all__,
    "FlowMPError", "TransportError", "FlowMPTimeout", "ProtocolError", "APIError", "RejectedError",
    "UnauthorizedError", "NotFoundError", "PayloadTooLargeError", "ServerError", "ServiceUnavailableError",
]
