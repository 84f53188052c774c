"""Exceptions of the FlowMP client. Every one derives from `FlowMPError`:

    FlowMPError
    ├── TransportError              the request did not get an answer (connection refused,
    │   │                           reset, DNS, ...)
    │   └── FlowMPTimeout           no answer within the client's timeout (also a builtin
    │                               TimeoutError, so `except TimeoutError` catches it)
    ├── ProtocolError               an answer that does not follow the HTTP contract
    └── APIError                    the service answered with an error status; carries
        │                           .status_code, .field, .reason, .details, .request_id
        ├── RejectedError           400 / 422: malformed input or work over the server's bounds;
        │                           .field names it (e.g. "start", "obstacles[0].radius"),
        │                           .reason says why
        ├── UnauthorizedError       401: the server wants an API key (api_key=) and got none or
        │                           a wrong one
        ├── NotFoundError           404: unknown robot, scene or model (.field says which)
        ├── PayloadTooLargeError    413: request body over the service's limit
        └── ServerError             500 (and other 5xx): the service itself failed; quote
            │                       .request_id when reporting it (the service logged it)
            └── ServiceUnavailableError   503: models still loading, shutting down or a full
                                          queue (raised once the client's retries are spent)

A plan that runs but finds no valid trajectory is not an exception: `PlanResult.status`
says why (e.g. "START_IN_COLLISION", "TIMED_OUT") and `PlanResult.succeeded` is False.
Invalid arguments caught before anything is sent (e.g. NaN in `start`) raise ValueError.
"""
from __future__ import annotations

import builtins
from typing import Any

__all__ = [
    "FlowMPError", "TransportError", "FlowMPTimeout", "ProtocolError", "APIError", "RejectedError",
    "UnauthorizedError", "NotFoundError", "PayloadTooLargeError", "ServerError", "ServiceUnavailableError",
]


class FlowMPError(Exception):
    """Base of every error this client raises (except ValueError for bad arguments)."""


class TransportError(FlowMPError):
    """The request got no HTTP answer."""


class FlowMPTimeout(TransportError, builtins.TimeoutError):
    """No answer within the client's timeout."""


class ProtocolError(FlowMPError):
    """The service's answer does not follow the contract (not JSON, missing fields, ...)."""


class APIError(FlowMPError):
    """The service answered with an error status.

    status_code: the HTTP status
    field:       the request field the service blames (first detail), or None
    reason:      why (first detail)
    details:     every {"field", "reason", ...} item the service sent
    request_id:  the service's id for this request (quote it in bug reports)
    """

    def __init__(self, status_code: int, reason: str, field: str | None = None,
                 details: list[dict[str, Any]] | None = None, request_id: str | None = None):
        self.status_code = status_code
        self.field = field
        self.reason = reason
        self.details = list(details or [])
        self.request_id = request_id
        where = f"{field}: " if field else ""
        super().__init__(f"HTTP {status_code}: {where}{reason}")


class RejectedError(APIError):
    """400 / 422: the service rejected the request's content."""


class UnauthorizedError(APIError):
    """401: the service requires an API key and the request had none, or a wrong one."""


class NotFoundError(APIError):
    """404: unknown robot, scene or model."""


class PayloadTooLargeError(APIError):
    """413: the request body is larger than the service accepts."""


class ServerError(APIError):
    """500 (and other 5xx): the service failed; `.request_id` names its log entry."""


class ServiceUnavailableError(ServerError):
    """503: the service is not ready (models loading, shutting down) or its queue is full; the
    client has retried as its RetryPolicy allows before raising this."""
