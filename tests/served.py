"""`flowmp serve` as a real subprocess on 127.0.0.1 (for what a thread cannot show: the command
line, its environment, signals and the exit code)."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx

STARTUP_TIMEOUT_S = 120.0


def free_port() -> int:
    with socket.socket() as s:  # free now; the server binds it itself a moment later
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(base_url: str, process: subprocess.Popen, timeout: float = STARTUP_TIMEOUT_S) -> dict:
    """Until GET /ready answers 200; the last /health."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"flowmp serve exited with {process.returncode}: {process.stderr.read()[-3000:]}")
        try:
            if httpx.get(f"{base_url}/ready", timeout=2).status_code == 200:
                return httpx.get(f"{base_url}/health", timeout=2).json()
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"flowmp serve not ready after {timeout} s")


@contextmanager
def serve_process(args: list[str], env: dict[str, str], cwd: Path | None = None):
    """`python -m flowmp.service.cli serve ARGS` with `env` added to a clean FLOWMP_*-free
    environment; stopped (SIGTERM, then SIGKILL) when the block ends."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("FLOWMP_")}
    process = subprocess.Popen([sys.executable, "-m", "flowmp.service.cli", "serve", *args], env={**base, **env},
                               cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        process.stderr.close()
