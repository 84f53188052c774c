"""Checkpoints: weights in `.safetensors`, everything needed to use them in a JSON card
beside it (models.card: architecture, path, normalisation, dataset, training metrics,
recommended sampler settings). Never pickle."""
from __future__ import annotations

import hashlib
import logging
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from ..card import CheckpointError, ModelCard, read_card, write_card
from .network import TemporalUNet, inference_module
from .normalisation import Normalisation

__all__ = ["CheckpointError", "LoadedModel", "Normalisation", "file_sha256", "save_checkpoint", "load_checkpoint",
           "load_weights"]


_log = logging.getLogger(__name__)
_TRACE_LOCK = threading.Lock()  # concurrent first requests trace a model once
INFERENCE_ROWS = 32  # the rows of every sampler call (models.sampler.NETWORK_ROWS)


@dataclass(frozen=True)
class LoadedModel:
    """A checkpoint ready to sample: network in eval mode on `device`, and its card (whose
    sha256 the weights were checked against)."""

    card: ModelCard
    network: TemporalUNet
    device: torch.device
    _inference: list = field(default_factory=list, init=False, compare=False, repr=False)

    def inference_network(self) -> torch.nn.Module:
        """The network for sampling: on the CPU traced and frozen (network.inference_module, ~30%
        less time a call, the eager network's bits, tests/test_network.py), built on the first
        call (~0.3 s; the service's registry makes it when it loads the card) and kept; the eager
        network on other devices (where TorchScript's fusers could round differently) and where
        tracing fails (logged)."""
        if not self._inference:
            with _TRACE_LOCK:
                if not self._inference and self.device.type != "cpu":
                    self._inference.append(self.network)
                if not self._inference:
                    try:
                        self._inference.append(inference_module(self.network, INFERENCE_ROWS))
                    except (RuntimeError, AttributeError, torch.jit.Error) as exc:  # TorchScript cannot trace it (or is gone)
                        _log.warning("model %s samples with the eager network: tracing failed (%s)", self.id, exc)
                        self._inference.append(self.network)
        return self._inference[0]

    @property
    def id(self) -> str:
        return self.card.id

    @property
    def robot(self) -> str:
        return self.card.robot

    @property
    def scene(self) -> str | None:
        return self.card.scene

    @property
    def horizon(self) -> int:
        return self.card.network.horizon

    @property
    def path(self) -> str:
        return self.card.path

    @property
    def normalisation(self) -> Normalisation:
        return self.card.normalisation

    @property
    def sha256(self) -> str:
        return self.card.sha256 or ""


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(directory: Path, network: TemporalUNet, card: ModelCard) -> Path:
    """Write `<id>.safetensors` and `<id>.json`; the card gets the weights' name and sha256."""
    if card.network != network.config:
        raise CheckpointError(f"card {card.id!r} describes network {card.network}, not the one saved "
                              f"({network.config})")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / f"{card.id}.safetensors"
    state = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    save_file(state, str(weights), metadata={"id": card.id})
    path = directory / f"{card.id}.json"
    write_card(path, replace(card, weights=weights.name, sha256=file_sha256(weights)))
    return path


def load_checkpoint(card_path: Path, device: str | torch.device = "cpu") -> LoadedModel:
    card_path = Path(card_path)
    return load_weights(read_card(card_path), card_path.parent, device)


def load_weights(card: ModelCard, directory: Path, device: str | torch.device = "cpu") -> LoadedModel:
    """The network a card (read from `directory`) describes, with its weights checked against
    the card's sha256."""
    weights = Path(directory) / card.weights
    try:
        digest = file_sha256(weights)
        if digest != card.sha256:
            raise CheckpointError(f"{weights.name}: sha256 {digest[:12]} does not match its card ({card.sha256[:12]})")
        network = TemporalUNet(card.network)
        network.load_state_dict(load_file(str(weights)))
    except CheckpointError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"cannot load checkpoint {card.id!r} from {weights}: {exc}") from exc
    device = torch.device(device)
    network.to(device).eval()
    for p in network.parameters():
        p.requires_grad_(False)
    return LoadedModel(card, network, device)
