"""Service throughput with and without micro-batching: `python -m flowmp.bench.throughput`.

For each setting of the sampler's batcher (FLOWMP_MAX_BATCH 1 = off, and on) a `flowmp serve`
subprocess serves the dense2d checkpoint alone; closed-loop clients (1, 8, 32 at once, the
project's AsyncFlowMPClient in this process) send point_mass_2d plans in dense2d (25
trajectories, length 64, the card's recommended settings, free start/goal queries drawn with a
fixed seed) for a warm-up and then a measured window; the two servers take turns, each window
repeated. Reported: plans per second over the window, p50 / p99 client latency, errors, the
mean merged-call size from the server's /metrics. Written to bench/THROUGHPUT.md (and .csv)."""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import httpx
import numpy as np

from flowmp.models.queries import sample_queries
from flowmp.models.registry import shipped_checkpoint_dir
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene

from .service_benchmark import Server, machine_description
from .stage_table import parse_metrics

ROOT = Path(__file__).resolve().parent
MODEL = "point_mass_2d-dense2d"
SCENE = "dense2d"
CLIENTS = (1, 8, 32)


@dataclass(frozen=True)
class Setting:
    label: str
    max_batch: int
    wait_ms: float


@dataclass(frozen=True)
class Measurement:
    batching: str
    clients: int
    plans: int
    errors: int
    seconds: float
    plans_per_s: float
    p50_ms: float
    p99_ms: float
    mean_batch: float  # plans per merged sampler call (1.0 with batching off)


def _checkpoint_dir(into: Path) -> Path:
    """A directory holding the dense2d checkpoint alone (links), so the server loads only it."""
    for suffix in (".json", ".safetensors"):
        (into / f"{MODEL}{suffix}").symlink_to(shipped_checkpoint_dir() / f"{MODEL}{suffix}")
    return into


def _mean_batch(base_url: str) -> tuple[float, float]:
    series = parse_metrics(httpx.get(base_url + "/metrics", timeout=10).text)
    return (series.get(("flowmp_sampler_batch_size_sum", ()), 0.0),
            series.get(("flowmp_sampler_batch_size_count", ()), 0.0))


async def _load(base_url: str, clients: int, warmup_s: float, window_s: float, seed: int) -> tuple[list[float], int]:
    """Closed loop: `clients` tasks each send the next query as soon as the last answered.
    Latencies (s) of the plans answered inside the window, and the errors there (a client
    error, or a TIMED_OUT answer)."""
    from flowmp_client import AsyncFlowMPClient, FlowMPError

    robot = get_robot("point_mass_2d")
    queries = sample_queries(robot, tuple(load_scene(SCENE).obstacles), 256, seed)
    begin = time.perf_counter() + warmup_s
    end = begin + window_s
    latencies: list[float] = []
    errors = 0
    counter = iter(range(10**9))

    async def client_loop(client) -> None:
        nonlocal errors
        while time.perf_counter() < end:
            i = next(counter)
            q = queries[i % len(queries)]
            sent = time.perf_counter()
            try:
                result = await client.plan(robot="point_mass_2d", scene=SCENE, start=q.start, goal=q.goal,
                                           num_trajectories=25, length=64, seed=i, return_="best", timeout_s=60)
                failed = result.status.value == "TIMED_OUT"
            except FlowMPError:
                failed = True
            if failed:
                if begin <= time.perf_counter() <= end:
                    errors += 1
                continue
            done = time.perf_counter()
            if begin <= done <= end:
                latencies.append(done - sent)

    async with AsyncFlowMPClient(base_url, timeout=120) as client:
        await asyncio.gather(*(client_loop(client) for _ in range(clients)))
    return latencies, errors


def _run_once(server: Server, label: str, clients: int, warmup_s: float, window_s: float, seed: int) -> Measurement:
    before = _mean_batch(server.url)
    latencies, errors = asyncio.run(_load(server.url, clients, warmup_s, window_s, seed))
    after = _mean_batch(server.url)
    calls = after[1] - before[1]
    lat = np.asarray(latencies) * 1e3
    row = Measurement(label, clients, len(lat), errors, window_s, len(lat) / window_s,
                      float(np.percentile(lat, 50)) if len(lat) else float("nan"),
                      float(np.percentile(lat, 99)) if len(lat) else float("nan"),
                      (after[0] - before[0]) / calls if calls else 1.0)
    print(row, flush=True)
    return row


def measure(settings: list[Setting], clients_list: tuple[int, ...], repeats: int, warmup_s: float, window_s: float,
            seed: int, device: str) -> list[list[Measurement]]:
    """Both servers run side by side (an idle one costs nothing); for each client count the
    settings take turns, `repeats` times, so that a change in the machine's other load falls on
    both alike. One list of `repeats` measurements per (setting, client count)."""
    out: dict[tuple[str, int], list[Measurement]] = {}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        servers = []
        for setting in settings:
            env = {"FLOWMP_MAX_BATCH": str(setting.max_batch), "FLOWMP_BATCH_WAIT_MS": str(setting.wait_ms),
                   "FLOWMP_DEVICE": device, "FLOWMP_LOG_FORMAT": "text", "FLOWMP_MAX_QUEUE": "256",
                   "FLOWMP_MAX_TIMEOUT_S": "120"}
            directory = Path(tmp) / setting.label.split()[0]
            directory.mkdir()
            servers.append(stack.enter_context(Server(_checkpoint_dir(directory), env=env)))
        for clients in clients_list:
            for _ in range(repeats):
                for setting, server in zip(settings, servers):
                    out.setdefault((setting.label, clients), []).append(
                        _run_once(server, setting.label, clients, warmup_s, window_s, seed))
    return list(out.values())


def median_row(runs: list[Measurement]) -> Measurement:
    """The run of median throughput (its own latencies), with the errors of all runs."""
    ordered = sorted(runs, key=lambda r: r.plans_per_s)
    row = ordered[(len(ordered) - 1) // 2]
    return Measurement(**{**asdict(row), "errors": sum(r.errors for r in runs)})


def _load_average() -> str:
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def write_report(runs: list[list[Measurement]], out: Path, command: str, load_before: str, load_after: str,
                 elapsed_s: float, device: str) -> None:
    with out.with_suffix(".csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["run", *[fl.name for fl in fields(Measurement)]])
        writer.writeheader()
        writer.writerows({"run": i, **asdict(r)} for group in runs for i, r in enumerate(group))
    rows = [median_row(group) for group in runs]
    spread = {(g[0].batching, g[0].clients): (min(r.plans_per_s for r in g), max(r.plans_per_s for r in g))
              for g in runs}
    base = {r.clients: r for r in rows if r.batching == "off"}
    lines = [
        "# Service throughput, with and without micro-batching",
        "",
        f"Machine: {machine_description()}, device {device}. Load average (1, 5, 15 min) {load_before} when "
        f"the run began, {load_after} at its end: the machine runs other jobs beside this one, so these are "
        f"figures of a shared, loaded machine. Command: `{command}` ({elapsed_s / 60:.1f} min).",
        "",
        f"One `flowmp serve` with `{MODEL}` alone (2 planner workers, 1 torch thread each); closed-loop "
        "clients in the benchmark's process (the project's AsyncFlowMPClient); point_mass_2d plans in dense2d, "
        "25 trajectories, length 64, the card's recommended settings, `return: best` (so that the clients' "
        "parsing stays small beside the server's work), a fresh free query and seed per plan. "
        "Throughput counts the plans answered inside the measured window (after the warm-up). Both servers "
        "run side by side and take turns for each client count, each window repeated; a row is the run of "
        "median throughput (its latencies), the range is over the repeats, errors are summed over them "
        "(a client error or a TIMED_OUT answer).",
        "",
        "| batching | clients | plans/s | range | vs off | p50 ms | p99 ms | p99 / p50 | plans per sampler call "
        "| errors |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = r.plans_per_s / base[r.clients].plans_per_s if r.clients in base and base[r.clients].plans_per_s else 1.0
        low, high = spread[r.batching, r.clients]
        lines.append(f"| {r.batching} | {r.clients} | {r.plans_per_s:.2f} | {low:.2f}-{high:.2f} | {ratio:.2f}x | "
                     f"{r.p50_ms:.0f} | {r.p99_ms:.0f} | {r.p99_ms / r.p50_ms:.2f} | {r.mean_batch:.1f} | {r.errors} |")
    out.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, nargs="+", default=list(CLIENTS))
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds of load before the window")
    parser.add_argument("--window", type=float, default=15.0, help="seconds measured per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per setting and client count (taking turns)")
    parser.add_argument("--max-batch", type=int, default=32, help="FLOWMP_MAX_BATCH of the batched rows")
    parser.add_argument("--wait-ms", type=float, default=2.0, help="FLOWMP_BATCH_WAIT_MS of the batched rows")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=ROOT / "THROUGHPUT.md")
    args = parser.parse_args(argv)
    command = "python -m flowmp.bench.throughput " + " ".join(sys.argv[1:] if argv is None else argv)
    load_before, started = _load_average(), time.perf_counter()
    settings = [Setting("off", 1, 0.0), Setting(f"on ({args.max_batch}, {args.wait_ms:g} ms)", args.max_batch,
                                                args.wait_ms)]
    runs = measure(settings, tuple(args.clients), args.repeats, args.warmup, args.window, args.seed, args.device)
    write_report(runs, args.out, command.strip(), load_before, _load_average(), time.perf_counter() - started,
                 args.device)
    print(args.out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
