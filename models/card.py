"""The model card: the JSON beside a checkpoint's weights (ARCHITECTURE.md §3) as one typed record.

It is read and written here only (`read_card` / `write_card`, `card_from_json` /
`card_to_json`): checkpoints, the registry, calibration and `flowmp train` all go through it.
A key the card type does not know, or a required key that is missing, is a CheckpointError
that names the key and the file. Training history and calibration tables stay opaque rows.

The card's recommendation is the one source of sampling defaults (solver, steps, polish
iterations, guidance weights); `UNCALIBRATED` is what a freshly trained card says.
"""
from __future__ import annotations

import json
import types
import typing
from dataclasses import MISSING, dataclass, fields, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Callable, Mapping

from .baselines.ddpm_schedule import DDPMSchedule
from .field.network import NetworkConfig
from .field.normalisation import FIELDS as NORMALISATION_FIELDS
from .field.normalisation import Normalisation
from .field.path import PATHS
from .field.training import TrainConfig
from .requests import GuidanceWeights, Solver

FLOW_MATCHING = "flow_matching"
DDPM = "ddpm"  # the diffusion baseline (models.baselines.diffusion); the service skips these cards


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded (missing file, bad card, hash mismatch)."""


@dataclass(frozen=True)
class DatasetRecord:
    """Where the training data came from (the expert set's file and metadata)."""

    file: str
    sha256: str
    trajectories: int | None
    contexts: int | None
    contexts_solved: int | None
    per_context: int | None
    seed: int | None
    command: str | None
    code_version: str | None
    n_via: int | None

    @staticmethod
    def from_metadata(file: str, sha256: str, metadata: Mapping[str, Any]) -> "DatasetRecord":
        """From an expert set's metadata (models.experts), which keeps its trajectory count under
        "counts" (cards written before this read it from the top level and say null)."""
        keys = [f.name for f in fields(DatasetRecord) if f.name not in ("file", "sha256", "trajectories")]
        trajectories = metadata.get("trajectories", metadata.get("counts", {}).get("trajectories"))
        return DatasetRecord(file, sha256, trajectories=trajectories, **{k: metadata.get(k) for k in keys})


@dataclass(frozen=True)
class ValidationLoss:
    """Per-channel validation loss of the kept (best) weights."""

    position: float
    velocity: float
    acceleration: float


@dataclass(frozen=True, kw_only=True)
class TrainingRecord:
    """What `models.field.training.train_field` measured; `history` is one opaque row per
    validation ({"step", "train", "val"})."""

    parameters: int
    train_size: int
    val_size: int
    time_s: float
    best_step: int | None
    val_loss: ValidationLoss
    final_train_loss: float | None
    config: TrainConfig
    history: tuple[dict, ...]
    command: str | None = None
    # a DDPM run repeats its objective in its metrics (models.baselines.diffusion.train_ddpm)
    objective: str | None = None
    path: str | None = None
    diffusion: DDPMSchedule | None = None


@dataclass(frozen=True, kw_only=True)
class DistillationRecord:
    """How a distilled student was made (models.distill): its teacher's card and weights, the
    teacher's sampler that drew the (noise, trajectory) pairs, and how many."""

    teacher: str
    teacher_sha256: str
    teacher_solver: str
    teacher_steps: int
    contexts: int
    per_context: int
    pairs: int
    seed: int
    time_s: float
    teacher_training_command: str | None = None
    teacher_dataset_command: str | None = None


@dataclass(frozen=True, kw_only=True)
class AggregationRecord:
    """How a field was fine-tuned on aggregated data (models.aggregate): the card it started from,
    the queries of its scene it was asked (seed), those it failed alone, and how many of the
    fallback's trajectories for them joined its expert data (each `repeats` times)."""

    base: str
    base_sha256: str
    queries: int
    seed: int
    failed: int
    solved: int
    added: int
    repeats: int
    time_s: float
    base_training_command: str | None = None
    base_dataset_command: str | None = None


@dataclass(frozen=True, kw_only=True)
class Recommendation:
    """The sampler settings a request gets when it names none (ARCHITECTURE.md §4, §5), and the
    measurements behind them (models.calibration; one opaque dict per row, empty until
    calibrated)."""

    solver: Solver
    steps: int
    polish_iterations: int
    guidance: GuidanceWeights
    chosen_by: str
    solver_table: tuple[dict, ...] = ()
    guidance_table: tuple[dict, ...] = ()
    polish_table: tuple[dict, ...] = ()

    def __post_init__(self):
        if self.steps < 1 or self.polish_iterations < 0:
            raise ValueError(f"recommended: steps must be >= 1 and polish_iterations >= 0, got {self.steps} and "
                             f"{self.polish_iterations}")


# The paper's setting (ARCHITECTURE.md §4: RK4, 30 steps, lambda 1; polish about 30): what
# `flowmp train` writes, and the reference that `flowmp calibrate` measures against.
UNCALIBRATED = Recommendation(solver=Solver.RK4, steps=30, polish_iterations=30,
                              guidance=GuidanceWeights(collision=1.0), chosen_by="default (not yet calibrated)")


@dataclass(frozen=True, kw_only=True)
class ModelCard:
    """Everything needed to use a checkpoint's weights. `weights` and `sha256` are written by
    `save_checkpoint` (a card read from disk always has them)."""

    id: str
    robot: str
    scene: str | None
    path: str
    objective: str
    normalisation: Normalisation
    network: NetworkConfig
    dataset: DatasetRecord
    training: TrainingRecord
    recommended: Recommendation
    diffusion: DDPMSchedule | None = None  # DDPM checkpoints only
    distillation: DistillationRecord | None = None  # distilled students only (models.distill)
    aggregation: AggregationRecord | None = None  # fine-tuned on aggregated data only (models.aggregate)
    note: str | None = None
    weights: str | None = None
    sha256: str | None = None

    def __post_init__(self):
        if self.objective == FLOW_MATCHING:
            if self.path not in PATHS:
                raise ValueError(f"path: unknown probability path {self.path!r} (known: {', '.join(PATHS)})")
            if self.diffusion is not None:
                raise ValueError("diffusion: only a ddpm card has a noise schedule")
        elif self.objective == DDPM:
            if self.path != DDPM or self.diffusion is None:
                raise ValueError("diffusion: a ddpm card needs path 'ddpm' and its noise schedule")
        else:
            raise ValueError(f"objective: unknown objective {self.objective!r} ({FLOW_MATCHING} | {DDPM})")
        sizes = {k: len(getattr(self.normalisation, k)) for k in NORMALISATION_FIELDS}
        if set(sizes.values()) != {self.network.dof}:
            raise ValueError(f"normalisation: needs {self.network.dof} values per entry (network.dof), got {sizes}")

    @property
    def horizon(self) -> int:
        return self.network.horizon


# --- reading -------------------------------------------------------------------------------

_SAVED_KEYS = ("weights", "sha256")  # optional in memory, required on disk
_SCALARS = {int: (int,), float: (int, float), str: (str,), bool: (bool,), type(None): (type(None),)}


def _accepts(value: Any, hint: Any) -> bool:
    """Whether a JSON scalar fits a scalar field type (int, float, str, bool, X | None);
    other field types are left to their decoder."""
    options = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    if not all(o in _SCALARS for o in options):
        return True
    if isinstance(value, bool) and bool not in options:
        return False  # JSON true is not a number
    return isinstance(value, tuple(t for o in options for t in _SCALARS[o]))


class _Reader:
    """Decodes the JSON of one card; every error names the key and the file."""

    def __init__(self, source: str):
        self.source = source

    def error(self, key: str, reason: str) -> CheckpointError:
        return CheckpointError(f"{self.source}: {key}: {reason}" if key else f"{self.source}: {reason}")

    def record(self, cls, data: Any, key: str, decode: Mapping[str, Callable[[Any, str], Any]] = {},
               required_extra: tuple[str, ...] = ()):
        """cls(**data): every key known, every required one present, scalars of their type;
        `decode` turns the values of nested fields into their records."""
        if not isinstance(data, Mapping):
            raise self.error(key, f"must be a JSON object, got {type(data).__name__}")
        known = {f.name: f for f in fields(cls)}
        hints = typing.get_type_hints(cls)
        for name in data:
            if name not in known:
                raise CheckpointError(f"{self.source}: unknown key {_join(key, name)!r}")
        for name, f in known.items():
            required = f.default is MISSING and f.default_factory is MISSING or name in required_extra
            if required and name not in data:
                raise CheckpointError(f"{self.source}: missing key {_join(key, name)!r}")
        values = {}
        for name, value in data.items():
            child = _join(key, name)
            if name in decode:
                values[name] = decode[name](value, child)
            elif _accepts(value, hints[name]):
                values[name] = value
            else:
                expected = getattr(hints[name], "__name__", str(hints[name]))
                raise self.error(child, f"expected {expected}, got {value!r}")
        try:
            return cls(**values)
        except (TypeError, ValueError) as exc:
            raise self.error(key, str(exc)) from exc

    def rows(self, value: Any, key: str) -> tuple[dict, ...]:
        if not isinstance(value, (list, tuple)) or not all(isinstance(r, dict) for r in value):
            raise self.error(key, "must be a list of JSON objects")
        return tuple(value)

    def ints(self, value: Any, key: str) -> tuple[int, ...]:
        integer = lambda v: isinstance(v, int) and not isinstance(v, bool)
        if not isinstance(value, (list, tuple)) or not all(integer(v) for v in value):
            raise self.error(key, "must be a list of integers")
        return tuple(value)

    def normalisation(self, value: Any, key: str) -> Normalisation:
        def numbers(v: Any, k: str) -> list:
            if not isinstance(v, (list, tuple)) or not all(_accepts(x, float) for x in v):
                raise self.error(k, "must be a list of numbers")
            return v
        data = self.record(_NormalisationKeys, value, key, {k: numbers for k in NORMALISATION_FIELDS})
        return Normalisation.from_dict(data.__dict__)

    def schedule(self, value: Any, key: str) -> DDPMSchedule | None:
        if value is None:
            return None
        if not isinstance(value, Mapping):
            raise self.error(key, "must be a JSON object")
        try:
            return DDPMSchedule.from_dict(value)
        except ValueError as exc:
            raise self.error(key, str(exc)) from exc

    def solver(self, value: Any, key: str) -> Solver:
        try:
            return Solver(value)
        except ValueError:
            raise self.error(key, f"unknown solver {value!r} ({', '.join(s.value for s in Solver)})") from None

    def training(self, value: Any, key: str) -> TrainingRecord:
        config = lambda v, k: self.record(TrainConfig, v, k, {"channel_mults": self.ints})
        return self.record(TrainingRecord, value, key, {
            "val_loss": lambda v, k: self.record(ValidationLoss, v, k), "config": config, "history": self.rows,
            "diffusion": self.schedule})

    def recommendation(self, value: Any, key: str) -> Recommendation:
        return self.record(Recommendation, value, key, {
            "solver": self.solver, "guidance": lambda v, k: self.record(GuidanceWeights, v, k),
            "solver_table": self.rows, "guidance_table": self.rows, "polish_table": self.rows})

    def card(self, value: Any) -> ModelCard:
        return self.record(ModelCard, value, "", {
            "normalisation": self.normalisation,
            "network": lambda v, k: self.record(NetworkConfig, v, k, {"channel_mults": self.ints}),
            "dataset": lambda v, k: self.record(DatasetRecord, v, k),
            "training": self.training, "recommended": self.recommendation, "diffusion": self.schedule,
            "distillation": lambda v, k: None if v is None else self.record(DistillationRecord, v, k),
            "aggregation": lambda v, k: None if v is None else self.record(AggregationRecord, v, k),
        }, required_extra=_SAVED_KEYS)


@dataclass(frozen=True)
class _NormalisationKeys:
    """The keys of a card's normalisation, checked like every other record's."""

    lower: list
    upper: list
    velocity_scale: list
    acceleration_scale: list


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def card_from_json(data: Any, source: str = "card") -> ModelCard:
    """The card of a saved checkpoint from its JSON value; `source` (the file) names errors."""
    return _Reader(source).card(data)


def read_card(path: Path) -> ModelCard:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"cannot read card {path}: {exc}") from exc
    return card_from_json(data, str(path))


def training_from_metrics(metrics: Mapping[str, Any], command: str | None = None) -> TrainingRecord:
    """The card's training record from a trainer's metrics (TrainingOutcome.metrics)."""
    return _Reader("training metrics").training(dict(metrics, command=command), "training")


# --- writing -------------------------------------------------------------------------------

def _json(value: Any) -> Any:
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, (Normalisation, DDPMSchedule)):
        return value.to_dict()
    if is_dataclass(value):
        # optional fields at their empty default (None, no rows) are left out: the JSON keeps its shape
        return {f.name: _json(getattr(value, f.name)) for f in fields(value)
                if not (f.default in (None, ()) and getattr(value, f.name) == f.default)}
    if isinstance(value, (tuple, list)):
        return [_json(v) for v in value]
    if isinstance(value, dict):
        return {k: _json(v) for k, v in value.items()}
    return value


def card_to_json(card: ModelCard) -> dict:
    return _json(card)


def write_card(path: Path, card: ModelCard) -> None:
    Path(path).write_text(json.dumps(card_to_json(card), indent=1))
