"""Does a timed-out plan free its worker? (ARCHITECTURE.md §7, "Bounded work".) Starts `flowmp serve`
with the shipped models and its default settings, measures a small plan's usual latency, sends
three of the heaviest plans the cost bound allows at once with `timeout_s` 0.5, and as soon as
they are answered, the small plan again. Before the deadline stopped the work itself, the small
plan waited behind the abandoned heavy ones (30 s and more); the target is its usual latency
within 1 s.

    python -m flowmp.bench.overload_check [--out bench/OVERLOAD.md] [--base-url URL]
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

# the service benchmark's request: dense2d, 25 trajectories, length 64, the card's recommended settings
SMALL = {"robot": "point_mass_2d", "scene": "dense2d", "start": [-0.8, -0.8], "goal": [0.8, 0.8],
         "num_trajectories": 25, "length": 64, "seed": 0}
# the heaviest the default bound allows: 256 x RK4-30 x 64 (sampling) and 122 x 256 x 128 (polish)
HEAVY = {**SMALL, "num_trajectories": 256, "steps": 30, "solver": "rk4", "polish_iterations": 122, "length": 1024,
         "return": "all", "timeout_s": 0.5}
USUAL_RUNS = 10
AFTER_RUNS = 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(port: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLOWMP_")}
    env.update(FLOWMP_PORT=str(port), FLOWMP_DEVICE="cpu", FLOWMP_LOG_LEVEL="warning")
    process = subprocess.Popen([sys.executable, "-m", "flowmp.service.cli", "serve"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"flowmp serve exited with {process.returncode}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/ready", timeout=2).status_code == 200:
                return process
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    process.kill()
    raise RuntimeError("flowmp serve not ready after 300 s")


def _timed(http: httpx.Client, body: dict) -> tuple[float, str]:
    started = time.perf_counter()
    response = http.post("/plan", json=body)
    response.raise_for_status()
    return time.perf_counter() - started, response.json()["status"]


def measure(base_url: str) -> dict:
    with httpx.Client(base_url=base_url, timeout=120) as http:
        _timed(http, SMALL)  # first-request costs
        usual = [_timed(http, SMALL)[0] for _ in range(USUAL_RUNS)]

        def heavy(_: int) -> tuple[float, str]:
            with httpx.Client(base_url=base_url, timeout=120) as own:
                return _timed(own, HEAVY)

        with ThreadPoolExecutor(3) as pool:
            heavy_answers = list(pool.map(heavy, range(3)))
        after = [_timed(http, SMALL) for _ in range(AFTER_RUNS)]
    usual_p50 = statistics.median(usual)
    return {"usual_p50_s": usual_p50, "usual_max_s": max(usual),
            "heavy": heavy_answers, "after": after, "first_after_minus_usual_s": after[0][0] - usual_p50}


def report(result: dict) -> str:
    ok = result["first_after_minus_usual_s"] <= 1.0 and all(s == "TIMED_OUT" for _, s in result["heavy"])
    lines = ["# A timed-out plan frees its worker", "",
             "`python -m flowmp.bench.overload_check`: `flowmp serve` with the shipped models and default settings "
             "(2 planner workers, 1 torch thread each), CPU, on a shared, loaded 2-core machine.", "",
             f"- small plan (dense2d, 25 trajectories, length 64, recommended settings), usual latency over "
             f"{USUAL_RUNS} runs: p50 {result['usual_p50_s'] * 1e3:.0f} ms, max {result['usual_max_s'] * 1e3:.0f} ms",
             "- three heavy plans at once (256 trajectories, RK4-30, polish 122, length 1024: the most the default "
             "cost bound allows), `timeout_s` 0.5: " + ", ".join(f"{s} in {t * 1e3:.0f} ms" for t, s in result["heavy"]),
             "- the small plan right after: " + ", ".join(f"{t * 1e3:.0f} ms ({s})" for t, s in result["after"]),
             f"- first small plan after the heavy ones minus the usual p50: "
             f"{result['first_after_minus_usual_s'] * 1e3:+.0f} ms (target: within 1 s) — "
             f"{'met' if ok else 'NOT met'}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/OVERLOAD.md")
    parser.add_argument("--base-url", default=None, help="a running service (default: start one)")
    args = parser.parse_args(argv)
    process = None
    base_url = args.base_url
    if base_url is None:
        port = _free_port()
        process = _start_server(port)
        base_url = f"http://127.0.0.1:{port}"
    try:
        text = report(measure(base_url))
    finally:
        if process is not None:
            process.terminate()
            process.wait(timeout=60)
    Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
