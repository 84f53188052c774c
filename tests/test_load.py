"""A bounded load test on 127.0.0.1: LOAD_CLIENTS concurrent closed-loop clients (the project's
AsyncFlowMPClient) against one `flowmp serve` process with micro-batching on, for a warm-up and
then a measured window. Zero errors; the p50 / p99 latency is printed; the server's resident
memory grows by at most 5 % over the window. The issue asks 32 clients for 30 s; the window is
LOAD_WINDOW_S (15 s) so that the suite stays well under 10 minutes on the 2-core dev machine.
Speed targets are the benchmark's (bench/throughput.py), not this test's."""
from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from .test_replicas import Replica, wait_until

LOAD_CLIENTS = 32
LOAD_WARMUP_S = 5.0
LOAD_WINDOW_S = 15.0
RSS_GROWTH = 0.05
BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.8, -0.8], "goal": [0.8, 0.75],
        "num_trajectories": 8, "fallback": "never", "timeout_s": 120.0}


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


@pytest.fixture(scope="module")
def served(tiny_checkpoints, tmp_path_factory):
    if not Path("/proc/self/status").exists():
        pytest.skip("resident memory is read from /proc")
    replica = Replica(tiny_checkpoints, tmp_path_factory.mktemp("load") / "server.log",
                      env={"FLOWMP_MAX_BATCH": "8", "FLOWMP_BATCH_WAIT_MS": "2", "FLOWMP_MAX_CONCURRENCY": "2",
                           "FLOWMP_MAX_QUEUE": str(2 * LOAD_CLIENTS), "FLOWMP_MAX_TIMEOUT_S": "120"})
    try:
        wait_until(replica.ready, "server")
        yield replica
    finally:
        replica.stop()


async def _load(url: str, pid: int) -> tuple[list[float], list[str], list[int], int, int]:
    from flowmp_client import AsyncFlowMPClient, FlowMPError

    begin = time.perf_counter() + LOAD_WARMUP_S
    end = begin + LOAD_WINDOW_S
    latencies: list[float] = []
    errors: list[str] = []
    rss: dict[str, int] = {}
    answered = [0] * LOAD_CLIENTS

    async def one_client(client, k: int) -> None:
        i = 0
        while time.perf_counter() < end:
            sent = time.perf_counter()
            try:
                result = await client.plan(**{**BODY, "seed": 10_000 * k + i})
                if result.status.value == "TIMED_OUT":
                    errors.append(f"TIMED_OUT after {time.perf_counter() - sent:.1f} s")
                else:
                    answered[k] += 1
            except FlowMPError as exc:
                errors.append(f"{type(exc).__name__}: {exc}")
            done = time.perf_counter()
            if begin <= done <= end:
                latencies.append(done - sent)
            i += 1

    async def memory() -> None:
        await asyncio.sleep(max(0.0, begin - time.perf_counter()))
        rss["start"] = rss_bytes(pid)
        await asyncio.sleep(max(0.0, end - time.perf_counter()))
        rss["end"] = rss_bytes(pid)

    async with AsyncFlowMPClient(url, timeout=120) as client:
        await asyncio.gather(memory(), *(one_client(client, k) for k in range(LOAD_CLIENTS)))
    return latencies, errors, answered, rss["start"], rss["end"]


def test_concurrent_clients_get_answers_and_memory_stays_flat(served):
    latencies, errors, answered, rss_start, rss_end = asyncio.run(_load(served.url, served.proc.pid))
    assert not errors, errors[:5]
    assert min(answered) >= 1 and latencies  # no client starved; answers inside the window
    p50, p99 = (float(np.percentile(latencies, q)) * 1e3 for q in (50, 99))
    growth = rss_end / rss_start - 1.0
    print(f"\n{len(latencies)} plans in {LOAD_WINDOW_S:.0f} s from {LOAD_CLIENTS} clients: "
          f"{len(latencies) / LOAD_WINDOW_S:.1f} plans/s, p50 {p50:.0f} ms, p99 {p99:.0f} ms; "
          f"resident memory {rss_start / 2**20:.0f} -> {rss_end / 2**20:.0f} MiB ({100 * growth:+.1f} %)")
    assert growth <= RSS_GROWTH
