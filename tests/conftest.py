"""Shared fixtures: a tiny random checkpoint directory and real uvicorn servers on 127.0.0.1.

`tiny_checkpoints` holds one random TemporalUNet (dof 2, base_channels 8) for point_mass_2d in
simple2d, saved with the project's own save_checkpoint, so /plan is cheap but walks the whole
pipeline (sampling, fit, polish, Coal, Ruckig); `write_tiny_panda_checkpoint` writes a 7-DOF one
for the Panda. `server` serves it; `shipped_server` serves
models/checkpoints (tests using it skip while no card is shipped). httpx.ASGITransport would
not run the lifespan, so these are real servers in a background thread.
"""
from __future__ import annotations

import socket
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
import uvicorn

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "clients") not in sys.path:  # the client distribution, when not pip-installed
    sys.path.append(str(ROOT / "clients"))

from flowmp.models.card import (UNCALIBRATED, DatasetRecord, ModelCard, Recommendation,  # noqa: E402
                                training_from_metrics)
from flowmp.models.field.checkpoint import Normalisation, save_checkpoint  # noqa: E402
from flowmp.models.field.network import NetworkConfig, TemporalUNet  # noqa: E402
from flowmp.models.registry import shipped_checkpoint_dir  # noqa: E402
from flowmp.models.requests import GuidanceWeights, Solver  # noqa: E402
from flowmp.service.app import create_app  # noqa: E402
from flowmp.service.settings import Settings  # noqa: E402

TINY_MODEL_ID = "tiny_point_mass_2d_simple2d"
STARTUP_TIMEOUT_S = 60.0


# what a test network's card says about data and training it never had
NO_DATASET = DatasetRecord(file="none.npz", sha256="0" * 64, trajectories=None, contexts=None, contexts_solved=None,
                           per_context=None, seed=None, command=None, code_version=None, n_via=None)
NO_TRAINING = {"parameters": 0, "train_size": 0, "val_size": 0, "time_s": 0.0, "best_step": 0,
               "val_loss": {"position": 1.0, "velocity": 1.0, "acceleration": 1.0}, "final_train_loss": 1.0,
               "config": {}, "history": [{"step": i, "train": 1.0} for i in range(50)]}


def tiny_card(network_config: NetworkConfig, model_id: str = "tiny", normalisation: Normalisation | None = None,
              metrics: dict | None = None, **fields) -> ModelCard:
    """A complete card for a test network: `fields` override robot, scene, path, objective,
    recommended, ...; `metrics` are a trainer's (TrainingOutcome.metrics)."""
    ones = np.ones(network_config.dof)
    defaults = dict(robot="point_mass_2d", scene=None, path="linear", objective="flow_matching",
                    normalisation=normalisation or Normalisation(-ones, ones.copy(), ones.copy(), ones.copy()),
                    dataset=NO_DATASET, training=training_from_metrics(metrics or NO_TRAINING),
                    recommended=UNCALIBRATED)
    return ModelCard(id=model_id, network=network_config, **{**defaults, **fields})



def write_tiny_checkpoint(directory: Path, model_id: str = TINY_MODEL_ID, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    network = TemporalUNet(NetworkConfig(dof=2, base_channels=8, channel_mults=(1, 2)))
    ones = np.ones(2)
    card = tiny_card(network.config, model_id, scene="simple2d",
                     normalisation=Normalisation(lower=-ones, upper=ones.copy(), velocity_scale=ones.copy(),
                                                 acceleration_scale=ones * 5),
                     recommended=Recommendation(solver=Solver.EULER, steps=4, polish_iterations=30,
                                                guidance=GuidanceWeights(collision=1.0),
                                                chosen_by="a test checkpoint"))
    return save_checkpoint(directory, network, card)


TINY_PANDA_ID = "tiny_panda"


def write_tiny_panda_checkpoint(directory: Path, model_id: str = TINY_PANDA_ID, seed: int = 0) -> Path:
    """A random 7-DOF network for the Panda (no scene: the robot's only card), normalised to its
    joint limits: the whole Panda pipeline runs on it, whatever it samples."""
    from flowmp.models.robots import get_robot

    panda = get_robot("panda")
    torch.manual_seed(seed)
    network = TemporalUNet(NetworkConfig(dof=panda.dof, base_channels=8, channel_mults=(1, 2)))
    ones = np.ones(panda.dof)
    card = tiny_card(network.config, model_id, robot="panda", scene=None,
                     normalisation=Normalisation(lower=panda.lower.copy(), upper=panda.upper.copy(),
                                                 velocity_scale=ones.copy(), acceleration_scale=ones * 5),
                     recommended=Recommendation(solver=Solver.EULER, steps=4, polish_iterations=30,
                                                guidance=GuidanceWeights(collision=1.0),
                                                chosen_by="a test checkpoint"))
    return save_checkpoint(directory, network, card)


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("checkpoints")
    write_tiny_checkpoint(directory)
    return directory


@dataclass(frozen=True)
class RunningServer:
    base_url: str
    settings: Settings


@contextmanager
def run_server(settings: Settings, wait_ready: bool = True):
    """A real uvicorn server for create_app(settings) on a free 127.0.0.1 port, in a thread.
    The socket is bound here and handed to uvicorn, so there is no port race."""
    torch_threads = torch.get_num_threads()  # the lifespan sets them process-wide; restored below
    # proto=IPPROTO_TCP: asyncio sets TCP_NODELAY only on such sockets (else ~40 ms per request)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(create_app(settings), log_level="warning", lifespan="on", timeout_graceful_shutdown=5)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True, name=f"uvicorn-{port}")
    thread.start()
    base_url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if not thread.is_alive():
                raise RuntimeError("uvicorn exited during start-up")
            try:
                health = httpx.get(f"{base_url}/health", timeout=2.0).json()
                if health["ready"] or (not wait_ready and server.started):
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"server not ready after {STARTUP_TIMEOUT_S} s")
            time.sleep(0.05)
        yield RunningServer(base_url, settings)
    finally:
        server.should_exit = True
        thread.join(timeout=15)
        sock.close()
        torch.set_num_threads(torch_threads)


def tiny_settings(directory: Path, **overrides) -> Settings:
    # one torch thread per planner worker: on a small shared machine more threads than free
    # cores slow the tiny network's convolutions down by an order of magnitude
    return Settings(**{"checkpoint_dir": directory, "device": "cpu", "max_concurrency": 2, "torch_threads": 1,
                       "coal_threads": None, **overrides})


@pytest.fixture(scope="module")
def server(tiny_checkpoints) -> RunningServer:
    with run_server(tiny_settings(tiny_checkpoints)) as running:
        yield running


@pytest.fixture(scope="module")
def base_url(server) -> str:
    return server.base_url


def shipped_cards() -> list[Path]:
    return sorted(shipped_checkpoint_dir().glob("*.json"))


@pytest.fixture(scope="module")
def shipped_server() -> RunningServer:
    if not shipped_cards():
        pytest.skip(f"no checkpoint card shipped in {shipped_checkpoint_dir()}")
    with run_server(Settings(checkpoint_dir=None, device="cpu", torch_threads=1, coal_threads=None)) as running:
        yield running
