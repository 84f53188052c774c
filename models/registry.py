"""The set of checkpoints a planner can use, loaded once, and the choice of one for a
request: an explicit model id, else the (robot, scene) checkpoint, else the robot's
scene-agnostic prior (scene "random")."""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch

from .card import FLOW_MATCHING, CheckpointError, ModelCard, read_card
from .field.checkpoint import LoadedModel, load_weights
from .robots import get_robot
from .scenes import load_scene

RANDOM_SCENE = "random"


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
                model = load_weights(card, directory, device)
                models[model.id] = model
            except CheckpointError as exc:
                errors.append(str(exc))
        return ModelRegistry(models, device, tuple(errors))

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
