"""The set of checkpoints a planner can use, loaded once, and the choice of one for a
request: an explicit model id, else the (robot, scene) checkpoint, else the robot's
scene-agnostic prior (scene "random")."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from .card import FLOW_MATCHING, NORMALISATION_FIELDS, CheckpointError, ModelCard, read_card
from .field.checkpoint import LoadedModel, load_weights
from .robots import get_robot
from .scenes import load_scene

RANDOM_SCENE = "random"
log = logging.getLogger("flowmp.models.registry")


class UnknownModelError(KeyError):
    """Raised for a model id that no loaded checkpoint has."""


class NoModelError(LookupError):
    """Raised when no checkpoint serves a robot at all."""


def shipped_checkpoint_dir() -> Path:
    return Path(str(resources.files("flowmp.models") / "checkpoints"))


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@dataclass(frozen=True)
class ModelRegistry:
    models: dict[str, LoadedModel]
    device: torch.device
    errors: tuple[str, ...] = ()

    @staticmethod
    def from_directory(directory: Path | None = None, device: str | torch.device | None = None) -> "ModelRegistry":
        """Load every `<id>.json` card (with its weights) in `directory`. Broken checkpoints are
        collected in `errors` so the service can report itself degraded instead of hiding them.
        Cards of other objectives (the diffusion baseline's "ddpm") are not planners: skipped."""
        directory = Path(directory) if directory is not None else shipped_checkpoint_dir()
        device = torch.device(device) if device is not None else default_device()
        models, errors = {}, []
        for path in sorted(directory.glob("*.json")):
            try:
                card = read_card(path)
                if card.objective != FLOW_MATCHING:
                    continue
                _check_servable(card, path)
                model = load_weights(card, directory, device)
                _check_network(model, path)
            except CheckpointError as exc:
                errors.append(str(exc))
                continue
            except Exception as exc:  # whatever a broken file raises, only its own model is lost
                log.exception("checkpoint %s failed to load", path)
                errors.append(f"cannot load checkpoint {path.name}: {type(exc).__name__}: {exc}")
                continue
            if model.id in models:
                errors.append(f"{path.name}: model id {model.id!r} is already loaded from another card; skipped")
                continue
            models[model.id] = model
        return ModelRegistry(models, device, tuple(errors))

    def without(self, model_id: str, reason: str) -> "ModelRegistry":
        """This registry less one model (e.g. one whose warm-up failed), the reason kept in `errors`."""
        models = {k: v for k, v in self.models.items() if k != model_id}
        return ModelRegistry(models, self.device, (*self.errors, f"model {model_id}: {reason}"))

    def cards(self) -> list[ModelCard]:
        return [m.card for m in self.models.values()]

    def select(self, robot: str, scene: str | None = None, model_id: str | None = None) -> LoadedModel:
        get_robot(robot)  # raises UnknownRobotError
        if scene is not None:
            load_scene(scene)  # raises UnknownSceneError
        if model_id is not None:
            if model_id not in self.models:
                raise UnknownModelError(f"unknown model {model_id!r}; loaded: {', '.join(sorted(self.models))}")
            return self.models[model_id]
        candidates = [m for m in self.models.values() if m.robot == robot]
        for wanted in (scene, RANDOM_SCENE):
            for m in candidates:
                if m.scene == wanted:
                    return m
        if candidates:
            return candidates[0]
        raise NoModelError(f"no checkpoint is loaded for robot {robot!r}")


def _check_servable(card: ModelCard, path: Path) -> None:
    """What a well-formed card must also name to be planned with: a known robot, a known scene
    (or none, or the scene-agnostic "random"), and a weights file beside it."""
    try:
        get_robot(card.robot)
        if card.scene not in (None, RANDOM_SCENE):
            load_scene(card.scene)
    except KeyError as exc:  # UnknownRobotError, UnknownSceneError
        raise CheckpointError(f"{path}: {exc.args[0] if exc.args else exc}") from None
    if not card.weights or Path(card.weights).name != card.weights:
        raise CheckpointError(f"{path}: weights: must name a file beside the card, got {card.weights!r}")
    norm = card.normalisation
    if not all(np.all(np.isfinite(getattr(norm, k))) for k in NORMALISATION_FIELDS):
        raise CheckpointError(f"{path}: normalisation: every value must be finite")
    if not (np.all(norm.upper > norm.lower) and np.all(norm.velocity_scale > 0) and np.all(norm.acceleration_scale > 0)):
        raise CheckpointError(f"{path}: normalisation: needs upper > lower and positive scales")


def _check_network(model: LoadedModel, path: Path) -> None:
    """One evaluation of the field at mid flow time on the zero state: weights that load but
    cannot be evaluated at the card's horizon, or give NaN, are caught here and not in a request."""
    net = model.card.network
    x = torch.zeros((1, net.state_channels + net.extra_input_channels, model.horizon), device=model.device)
    field_shape = (1, net.state_channels, model.horizon)  # a higher-order path's extra channels are inputs only
    with torch.inference_mode():
        out = model.inference_network()(x, torch.full((1,), 0.5, device=model.device),
                                        torch.zeros((1, 2 * net.dof), device=model.device))
    if tuple(out.shape) != field_shape or not bool(torch.isfinite(out).all()):
        raise CheckpointError(f"{path}: the network's field is not finite (or not of the field's shape {field_shape}) "
                              "at the zero state")
