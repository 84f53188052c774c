"""Scale-out without a Docker engine: the topology of docker/compose.yaml on 127.0.0.1. Two
`flowmp serve` processes behind Debian's nginx running docker/nginx.conf (its upstream pointed
at the two local ports): plans spread over both replicas, one replica is killed mid-load, and
no request fails (nginx hands a request whose replica died to the other one). The replicas'
JSON log lines carry the request id. `make test` installs nginx when it is missing and it can
(root with apt-get); otherwise this module skips, saying why."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from . import prom

ROOT = Path(__file__).resolve().parent.parent
NGINX = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx", "/usr/local/sbin/nginx") if os.path.exists(p)),
                                      None)
pytestmark = pytest.mark.skipif(NGINX is None, reason="nginx is not installed (`make test` installs it as root with "
                                                      "apt-get; or `apt-get install -y nginx`)")
BODY = {"robot": "point_mass_2d", "scene": "simple2d", "start": [-0.8, -0.8], "goal": [0.8, 0.75],
        "num_trajectories": 4, "seed": 1, "return": "best", "fallback": "never"}
START_TIMEOUT_S = 120


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(check, what: str, timeout: float = START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if check():
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{what} not up after {timeout} s")


class Replica:
    """One `flowmp serve` process (FLOWMP_* settings from `env`), its log lines (stderr) in a file."""

    def __init__(self, checkpoints: Path, log: Path, env: dict[str, str] | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        env = {**os.environ, "FLOWMP_LOG_FORMAT": "json", "FLOWMP_TORCH_THREADS": "1", "FLOWMP_MAX_CONCURRENCY": "1",
               **(env or {})}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "flowmp.service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--checkpoints", str(checkpoints), "--device", "cpu", "--log-level", "info"],
            env=env, stdout=subprocess.DEVNULL, stderr=log.open("w"))

    def ready(self) -> bool:
        if self.proc.poll() is not None:
            raise RuntimeError(f"replica on {self.port} exited: {self.log.read_text()[-2000:]}")
        return httpx.get(self.url + "/health", timeout=2).json()["ready"]

    def plans(self) -> float:
        return prom.total(httpx.get(self.url + "/metrics", timeout=5).text, "flowmp_plans_total")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def nginx_conf(directory: Path, listen: int, upstreams: list[int]) -> Path:
    """docker/nginx.conf with its upstream on the local replicas and its listen port moved."""
    text = (ROOT / "docker" / "nginx.conf").read_text()
    servers = "\n".join(f"        server 127.0.0.1:{p} max_fails=1 fail_timeout=5s;" for p in upstreams)
    text, n_server = re.subn(r"^\s*server flowmp:8000[^;]*;", servers, text, flags=re.M)
    text, n_listen = re.subn(r"listen 8080;", f"listen 127.0.0.1:{listen};", text)
    assert n_server == 1 and n_listen == 1, "docker/nginx.conf changed shape"
    path = directory / "nginx.conf"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def topology(tiny_checkpoints, tmp_path_factory):
    directory = tmp_path_factory.mktemp("replicas")
    replicas = [Replica(tiny_checkpoints, directory / f"replica-{i}.log") for i in range(2)]
    port = free_port()
    conf = nginx_conf(directory, port, [r.port for r in replicas])
    check = subprocess.run([NGINX, "-t", "-p", str(directory), "-c", str(conf), "-g", f"pid {directory}/nginx.pid;"],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    nginx = subprocess.Popen([NGINX, "-p", str(directory), "-c", str(conf),
                              "-g", f"daemon off; pid {directory}/nginx.pid;"], stderr=(directory / "nginx.log").open("w"))
    try:
        for r in replicas:
            wait_until(r.ready, f"replica {r.port}")
        url = f"http://127.0.0.1:{port}"
        wait_until(lambda: httpx.get(url + "/health", timeout=2).status_code == 200, "nginx")
        yield url, replicas
    finally:
        nginx.terminate()
        nginx.wait(timeout=10)
        for r in replicas:
            r.stop()


def test_plans_spread_over_replicas_and_survive_a_killed_one(topology):
    from flowmp_client import FlowMPClient, FlowMPError

    url, (doomed, survivor) = topology
    outcomes: list[str] = []
    failures: list[str] = []
    stop = threading.Event()
    lock = threading.Lock()

    def client_loop(k: int) -> None:
        with FlowMPClient(url, timeout=60) as client:
            i = 0
            while not stop.is_set():
                try:
                    result = client.plan(**{**{key: v for key, v in BODY.items() if key != "return"},
                                            "seed": 1000 * k + i, "return_": "best"})
                    with lock:
                        outcomes.append(result.status.value)
                except FlowMPError as exc:
                    with lock:
                        failures.append(f"{type(exc).__name__}: {exc}")
                i += 1

    threads = [threading.Thread(target=client_loop, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    try:
        wait_until(lambda: doomed.plans() >= 3 and survivor.plans() >= 3, "plans on both replicas", timeout=90)
        before_kill = len(outcomes)
        doomed.proc.send_signal(signal.SIGKILL)  # a crash, mid-load: some of its plans are in flight
        doomed.proc.wait(timeout=10)
        served_before = survivor.plans()
        wait_until(lambda: survivor.plans() >= served_before + 20, "plans after the kill", timeout=120)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=120)
    assert not failures, failures[:5]
    assert len(outcomes) > before_kill + 10 and set(outcomes) <= {"SUCCESS", "NO_VALID_TRAJECTORY"}
    # the survivor answers everything now, directly and through nginx
    assert httpx.post(url + "/plan", json=BODY, timeout=60).status_code == 200


def test_replica_log_lines_are_json_with_the_request_id(topology):
    url, replicas = topology
    alive = [r for r in replicas if r.proc.poll() is None]
    response = httpx.post(url + "/plan", json={**BODY, "robot": "no_such_robot"}, timeout=30,
                          headers={"x-request-id": "replica-log-check"})
    assert response.status_code == 404 and response.headers["x-request-id"] == "replica-log-check"
    records = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not records:
        for r in alive:
            for line in r.log.read_text().splitlines():
                if line.strip():
                    records.append(json.loads(line))  # every line is one JSON object
        records = [rec for rec in records if rec.get("request_id") == "replica-log-check"]
        time.sleep(0.2)
    assert records, "no log line names the request"
    assert {"time", "level", "logger", "message"} <= set(records[0])
