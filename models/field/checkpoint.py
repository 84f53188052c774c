"""Checkpoints: weights in `.safetensors`, everything needed to use them in a JSON card
beside it (architecture, path, normalisation, dataset, training metrics, recommended
sampler settings). Never pickle."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from .network import NetworkConfig, TemporalUNet


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded (missing file, bad card, hash mismatch)."""


@dataclass(frozen=True)
class Normalisation:
    """Positions map [lower, upper] -> [-1, 1]; the phase derivatives of the normalised
    positions are then divided by velocity_scale / acceleration_scale (per axis)."""

    lower: np.ndarray
    upper: np.ndarray
    velocity_scale: np.ndarray
    acceleration_scale: np.ndarray

    def to_dict(self) -> dict:
        return {k: [float(x) for x in getattr(self, k)] for k in ("lower", "upper", "velocity_scale", "acceleration_scale")}

    @staticmethod
    def from_dict(d: dict) -> "Normalisation":
        return Normalisation(*(np.asarray(d[k], dtype=float) for k in ("lower", "upper", "velocity_scale", "acceleration_scale")))

    def _t(self, name: str, like: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(getattr(self, name), dtype=like.dtype, device=like.device)

    def encode(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Physical channels (N, H, d) -> network state X (N, 3d, H)."""
        half = 0.5 * (self._t("upper", q) - self._t("lower", q))
        qn = (q - self._t("lower", q)) / half - 1.0
        vn = qd / half / self._t("velocity_scale", q)
        an = qdd / half / self._t("acceleration_scale", q)
        return torch.cat([qn, vn, an], dim=-1).transpose(1, 2)

    def decode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Network state X (N, 3d, H) -> physical channels Q, Q', Q'' (N, H, d)."""
        d = x.shape[1] // 3
        xt = x.transpose(1, 2)
        half = 0.5 * (self._t("upper", x) - self._t("lower", x))
        q = (xt[..., :d] + 1.0) * half + self._t("lower", x)
        qd = xt[..., d:2 * d] * self._t("velocity_scale", x) * half
        qdd = xt[..., 2 * d:] * self._t("acceleration_scale", x) * half
        return q, qd, qdd

    def normalise_positions(self, q: torch.Tensor) -> torch.Tensor:
        half = 0.5 * (self._t("upper", q) - self._t("lower", q))
        return (q - self._t("lower", q)) / half - 1.0


@dataclass(frozen=True)
class LoadedModel:
    """A checkpoint ready to sample: network in eval mode on `device`, its card and sha256."""

    id: str
    card: dict
    network: TemporalUNet
    normalisation: Normalisation
    sha256: str
    device: torch.device

    @property
    def robot(self) -> str:
        return self.card["robot"]

    @property
    def scene(self) -> str | None:
        return self.card.get("scene")

    @property
    def horizon(self) -> int:
        return int(self.card["network"]["horizon"])

    @property
    def path(self) -> str:
        return self.card.get("path", "linear")

    @property
    def recommended(self) -> dict:
        return self.card.get("recommended", {})


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(directory: Path, model_id: str, network: TemporalUNet, card: dict) -> Path:
    """Write `<id>.safetensors` and `<id>.json`; the card gets the weights' sha256."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / f"{model_id}.safetensors"
    state = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    save_file(state, str(weights), metadata={"id": model_id})
    card = dict(card, id=model_id, weights=weights.name, sha256=file_sha256(weights),
                network=network.config.to_dict())
    path = directory / f"{model_id}.json"
    path.write_text(json.dumps(card, indent=1))
    return path


def load_checkpoint(card_path: Path, device: str | torch.device = "cpu") -> LoadedModel:
    card_path = Path(card_path)
    try:
        card = json.loads(card_path.read_text())
        weights = card_path.with_name(card["weights"])
        digest = file_sha256(weights)
        if digest != card["sha256"]:
            raise CheckpointError(f"{weights.name}: sha256 {digest[:12]} does not match its card ({card['sha256'][:12]})")
        network = TemporalUNet(NetworkConfig.from_dict(card["network"]))
        network.load_state_dict(load_file(str(weights)))
    except CheckpointError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"cannot load checkpoint {card_path}: {exc}") from exc
    device = torch.device(device)
    network.to(device).eval()
    for p in network.parameters():
        p.requires_grad_(False)
    return LoadedModel(card["id"], card, network, Normalisation.from_dict(card["normalisation"]), digest, device)
