"""Service settings: parsed once at the edge from keyword arguments or `FLOWMP_*` environment
variables (pydantic-settings), then handed to `create_app`. Nothing below the HTTP layer
reads them; each part gets the values it needs."""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def available_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """`Settings(port=9000)` or `FLOWMP_PORT=9000`; keyword arguments win over the environment."""

    model_config = SettingsConfigDict(env_prefix="FLOWMP_", extra="forbid", frozen=True)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    checkpoint_dir: Path | None = Field(None, description="None: the checkpoints shipped in models/checkpoints")
    device: str | None = Field(None, pattern=r"^(cpu|cuda(:\d+)?|mps)$",
                               description="torch device; None: cuda if available, else cpu")
    max_body_bytes: int = Field(1_000_000, ge=1, description="larger request bodies get 413")
    max_concurrency: int = Field(2, ge=1, le=64, description="planner worker threads")
    torch_threads: int | None = Field(None, ge=1, description="torch intra-op threads; None: cores / max_concurrency")
    warmup: bool = Field(True, description="run one tiny plan per model at start-up, before /plan opens")
    # micro-batching of the sampler (service.batching): concurrent plans of one model and sampler
    # setting share one network evaluation per solver stage
    max_batch: int = Field(1, ge=1, le=256, description="plans merged into one sampler call; 1: off")
    batch_wait_ms: float = Field(2.0, ge=0.0, le=1000.0,
                                 description="how long a batch's first plan waits for others to join")
    log_format: Literal["json", "text"] = Field("json", description="`flowmp serve`'s log lines")

    def resolved_torch_threads(self) -> int:
        # One intra-op thread per planner worker: on this 2-core CPU a plan took 123 ms (p50,
        # simple2d, euler-4, in-process) with 1 torch thread and 160 ms with 2.
        return self.torch_threads or max(1, available_cores() // self.max_concurrency)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings from the environment (cached; tests pass their own to create_app)."""
    return Settings()
