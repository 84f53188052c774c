"""Log lines of `flowmp serve`: one JSON object per line (python-json-logger) or plain text,
each carrying the request id of the request it belongs to (`request_id`, "-" outside one).

The id lives in a context variable that the request middleware sets (service.app); the
planner pool runs each plan in a copy of that context (service.batching.PlanRunner.job), so a
line logged by a worker names its request too. uvicorn's own loggers use the same handler."""
from __future__ import annotations

import logging
from contextvars import ContextVar

REQUEST_ID: ContextVar[str] = ContextVar("flowmp_request_id", default="-")

JSON_FIELDS = "%(asctime)s %(levelname)s %(name)s %(request_id)s %(message)s"
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"


class RequestIdFilter(logging.Filter):
    """Adds `request_id` to every record (the handlers' filter, so third-party loggers get it)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = REQUEST_ID.get()
        return True


def log_config(level: str = "info", fmt: str = "json") -> dict:
    """A logging.config.dictConfig for uvicorn.run(log_config=...): the root, flowmp's and
    uvicorn's loggers on one stderr handler."""
    if fmt == "json":
        formatter = {"()": "pythonjsonlogger.json.JsonFormatter", "fmt": JSON_FIELDS,
                     "rename_fields": {"asctime": "time", "levelname": "level", "name": "logger"}}
    else:
        formatter = {"format": TEXT_FORMAT}
    level = level.upper()
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "filters": {"request_id": {"()": RequestIdFilter}},
        "formatters": {"default": formatter},
        "handlers": {"default": {"class": "logging.StreamHandler", "stream": "ext://sys.stderr",
                                 "formatter": "default", "filters": ["request_id"]}},
        "root": {"handlers": ["default"], "level": level},
        "loggers": {name: {"handlers": [], "level": level, "propagate": True}
                    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "flowmp")},
    }
