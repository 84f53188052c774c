"""SIGTERM against a real `flowmp serve` process: intake stops at once, the plan in flight is
finished and answered, the process exits 0; a plan longer than the grace period is stopped and
answered TIMED_OUT before the process exits 0."""
from __future__ import annotations

import signal
import subprocess
import threading
import time

import httpx
import pytest

from .served import free_port, serve_process, wait_ready

BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.9, -0.9], "goal": [0.9, 0.9], "seed": 1,
        "fallback": "never", "steps": 2, "num_trajectories": 4, "polish_iterations": 5}
# seconds of work for the tiny network on one worker (64 x RK4-30 x 64 evaluation-waypoints)
MEDIUM = {**BODY, "num_trajectories": 64, "steps": 30, "solver": "rk4", "timeout_s": 60.0}
HEAVY = {**BODY, "num_trajectories": 256, "steps": 200, "solver": "rk4", "polish_iterations": 500, "length": 256,
         "timeout_s": 60.0}  # minutes of work


def _environment(checkpoints, port: int, grace_s: float) -> dict[str, str]:
    return {"FLOWMP_PORT": str(port), "FLOWMP_CHECKPOINT_DIR": str(checkpoints), "FLOWMP_DEVICE": "cpu",
            "FLOWMP_TORCH_THREADS": "1", "FLOWMP_MAX_CONCURRENCY": "1", "FLOWMP_LOG_LEVEL": "warning",
            "FLOWMP_SHUTDOWN_GRACE_S": str(grace_s), "FLOWMP_MAX_SAMPLING_COST": str(10**12),
            "FLOWMP_MAX_POLISH_COST": str(10**12)}


def _plan_in_background(base_url: str, body: dict) -> tuple[threading.Thread, list]:
    answers: list = []

    def run() -> None:
        try:
            answers.append(httpx.post(f"{base_url}/plan", json=body, timeout=120))
        except httpx.HTTPError as exc:  # recorded: the test says what it expected
            answers.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    return thread, answers


def _refused(base_url: str) -> bool:
    try:
        httpx.get(f"{base_url}/health", timeout=2)
    except httpx.TransportError:
        return True
    return False


def _exit_code(process: subprocess.Popen, timeout: float) -> int:
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"flowmp serve still running {timeout} s after SIGTERM")


def test_sigterm_finishes_the_plan_in_flight_and_exits_0(tiny_checkpoints):
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    with serve_process([], _environment(tiny_checkpoints, port, grace_s=60.0)) as process:
        wait_ready(base_url, process)
        started = time.perf_counter()
        thread, answers = _plan_in_background(base_url, MEDIUM)
        time.sleep(0.5)  # the plan is on the worker by now
        process.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        refused = _refused(base_url)
        thread.join()
        elapsed = time.perf_counter() - started
        code = _exit_code(process, 60.0)
    assert refused, "a new connection was still accepted after SIGTERM"
    answer = answers[0]
    assert isinstance(answer, httpx.Response) and answer.status_code == 200, answer
    assert answer.json()["status"] in {"SUCCESS", "NO_VALID_TRAJECTORY"}  # finished, not cut short
    assert answer.json()["timing_ms"]["sampling"] > 0 and elapsed > 0.5
    assert code == 0


def test_sigterm_stops_a_plan_longer_than_the_grace_period(tiny_checkpoints):
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    grace_s = 2.0
    with serve_process([], _environment(tiny_checkpoints, port, grace_s=grace_s)) as process:
        wait_ready(base_url, process)
        thread, answers = _plan_in_background(base_url, HEAVY)
        time.sleep(0.5)
        signalled = time.perf_counter()
        process.send_signal(signal.SIGTERM)
        thread.join()
        answered = time.perf_counter() - signalled
        code = _exit_code(process, 30.0)
        stopped = time.perf_counter() - signalled
    answer = answers[0]
    assert isinstance(answer, httpx.Response) and answer.status_code == 200, answer
    assert answer.json()["status"] == "TIMED_OUT"  # minutes of work, stopped within the grace period
    assert answered < grace_s + 5.0 and stopped < grace_s + 15.0  # generous: only that it is bounded
    assert code == 0
