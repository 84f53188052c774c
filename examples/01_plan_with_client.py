"""01 - Plan through the HTTP service with the Python client.

Starts `flowmp serve` on a free local port (or uses FLOWMP_URL when a service already runs),
waits until it is ready, plans one query across the maze and prints the best trajectory.
The learned field alone misses some maze queries (about one in five, bench/RESULTS.md); the
fallback stage (on by default) then adds RRT-Connect paths put through the same finish, so
`num_sampled` may exceed the 25 asked for; `fallback="never"` asks for the field alone. The
script exits with status 1 when no trajectory is valid.

    .venv/bin/python examples/01_plan_with_client.py
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from flowmp_client import FlowMPClient, FlowMPError


@contextmanager
def local_service():
    """The URL of a running service: FLOWMP_URL, or a `flowmp serve` started here."""
    if os.environ.get("FLOWMP_URL"):
        yield os.environ["FLOWMP_URL"]
        return
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    flowmp = Path(sys.executable).with_name("flowmp")
    server = subprocess.Popen([str(flowmp), "serve", "--port", str(port), "--log-level", "warning"])
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.terminate()
        server.wait(timeout=30)


def wait_until_ready(client: FlowMPClient, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if client.health().ready:  # /health answers while the models load; `ready` says when /plan is open
                return
        except FlowMPError:
            pass  # not listening yet
        time.sleep(0.2)
    raise TimeoutError("the service did not become ready")


def main() -> int:
    with local_service() as url, FlowMPClient(url) as client:
        wait_until_ready(client)
        result = client.plan(robot="point_mass_2d", scene="maze2d", start=[-0.85, 0.85], goal=[0.85, -0.85],
                             num_trajectories=25, seed=7)
        print(f"{result.status.value}: {result.num_valid}/{result.num_sampled} valid, "
              f"model {result.model.id}, {result.timing_ms.total:.0f} ms in the service")
        best = result.best
        if best is None:
            return 1
        speed = np.linalg.norm(best.qd, axis=1)
        print(f"best: {len(best.t)} waypoints over {best.duration:.2f} s, peak speed {speed.max():.2f} m/s, "
              f"clearance {best.min_clearance:.3f} m, limit ratio {best.limit_ratio:.2f}")
        for k in range(0, len(best.t), 16):
            print(f"  t = {best.t[k]:5.2f} s  q = {np.round(best.q[k], 3)}  qd = {np.round(best.qd[k], 3)}")
        return 0


if __name__ == "__main__":
    sys.exit(main())
