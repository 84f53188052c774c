"""Service settings: parsed once at the edge from keyword arguments or `FLOWMP_*` environment
variables (pydantic-settings), then handed to `create_app`. Nothing below the HTTP layer
reads them; each part gets the values it needs."""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from flowmp.models.budget import WorkLimits


def available_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """`Settings(port=9000)` or `FLOWMP_PORT=9000`; keyword arguments win over the environment.
    Every field is also the environment variable FLOWMP_<FIELD> (README.md lists them)."""

    model_config = SettingsConfigDict(env_prefix="FLOWMP_", extra="forbid", frozen=True)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    checkpoint_dir: Path | None = Field(None, description="None: the checkpoints shipped in models/checkpoints")
    device: str | None = Field(None, pattern=r"^(cpu|cuda(:\d+)?|mps)$",
                               description="torch device; None: cuda if available, else cpu")
    max_body_bytes: int = Field(1_000_000, ge=1, description="larger request bodies get 413")
    max_concurrency: int = Field(2, ge=1, le=64, description="planner worker threads")
    torch_threads: int | None = Field(None, ge=1, description="torch intra-op threads; None: cores / max_concurrency")
    coal_threads: int | None = Field(None, ge=1, description="Coal's threads for one plan's large collision check (the "
                                                           "arm); None: OMP_NUM_THREADS, else the cores (at most 4)")
    warmup: bool = Field(True, description="run one tiny plan per model at start-up, before /plan opens")
    log_level: str = Field("info", pattern=r"^(critical|error|warning|info|debug|trace)$",
                           description="uvicorn's log level")
    # bounded work (ARCHITECTURE.md §7): a request over a bound gets 422 naming it
    max_sampling_cost: int = Field(2_000_000, ge=1, description="trajectories x network evaluations x horizon per "
                                                                "request (256 x RK4-30 x 64 fits)")
    max_polish_cost: int = Field(4_000_000, ge=0, description="polish iterations x trajectories x dense points per "
                                                              "request (256 x 100 x 128 fits)")
    max_obstacles: int = Field(1024, ge=0, description="obstacles per request, the scene's and the request's")
    default_timeout_s: float = Field(10.0, gt=0, description="the deadline of a plan that names no timeout_s")
    max_timeout_s: float = Field(60.0, gt=0, description="the longest timeout_s a request may ask for")
    max_queue: int = Field(16, ge=0, description="plans waiting for a worker beyond those running; more get 503")
    # auth: with an API key set, every route but /health and /ready (and these, when false) needs it
    api_key: SecretStr | None = Field(None, description="Authorization: Bearer <key> or X-API-Key: <key>")
    metrics_need_key: bool = Field(True, description="GET /metrics needs the API key (when one is set)")
    docs_need_key: bool = Field(False, description="/docs, /redoc and /openapi.json need the API key")
    shutdown_grace_s: float = Field(20.0, ge=0, description="on SIGTERM, how long in-flight plans may finish")
    # micro-batching of the sampler (service.batching): concurrent plans of one model and sampler
    # setting share one network evaluation per solver stage
    max_batch: int = Field(1, ge=1, le=256, description="plans merged into one sampler call; 1: off")
    batch_wait_ms: float = Field(2.0, ge=0.0, le=1000.0,
                                 description="how long a batch's first plan waits for others to join")
    log_format: Literal["json", "text"] = Field("json", description="`flowmp serve`'s log lines")

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value):
        # FLOWMP_API_KEY="" (a compose template's ${FLOWMP_API_KEY:-}) means no key, not a key no client can send
        if isinstance(value, str) and not value.strip():
            return None
        if isinstance(value, SecretStr) and not value.get_secret_value().strip():
            return None
        return value

    @model_validator(mode="after")
    def _timeouts(self) -> "Settings":
        if self.default_timeout_s > self.max_timeout_s:
            raise ValueError(f"default_timeout_s ({self.default_timeout_s}) exceeds max_timeout_s ({self.max_timeout_s})")
        return self

    def work_limits(self) -> WorkLimits:
        return WorkLimits(sampling=self.max_sampling_cost, polish=self.max_polish_cost, obstacles=self.max_obstacles)

    def resolved_torch_threads(self) -> int:
        # One intra-op thread per planner worker: on this 2-core CPU a plan took 123 ms (p50,
        # simple2d, euler-4, in-process) with 1 torch thread and 160 ms with 2.
        return self.torch_threads or max(1, available_cores() // self.max_concurrency)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings from the environment (cached; tests pass their own to create_app)."""
    return Settings()


# what the service calls each bound in its error messages (models.budget.WorkCost.check)
BOUND_SETTINGS = {"sampling": "FLOWMP_MAX_SAMPLING_COST", "polish": "FLOWMP_MAX_POLISH_COST",
                  "obstacles": "FLOWMP_MAX_OBSTACLES"}
