"""Dataset aggregation for a trained field (ARCHITECTURE.md §3): the queries of its scene that the
field alone fails on, solved by the fallback, join its expert data, and the field is fine-tuned
on the union (DAgger's idea: train where the learner's own mistakes take it).

1. The field plans `queries` held-out requests of its scene as the service would (the card's
   recommendation, `fallback: never`), half of them with two to four obstacles it never saw
   (models.calibration.calibration_requests, from the aggregation's own seed).
2. Each request it answers with no valid trajectory is planned again with the fallback (RRT-Connect
   and the same finish); up to `per_query` of the fallback's valid trajectories, resampled as the
   expert data stores them (positions and phase derivatives at the field's horizon), are added,
   each `repeats` times, as new contexts.
3. The field's own weights are fine-tuned on the expert data plus these (its normalisation kept:
   the weights were trained in it), and the card records how (`AggregationRecord`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .calibration import calibration_requests
from .card import UNCALIBRATED, AggregationRecord, DatasetRecord, ModelCard, training_from_metrics
from .experts import ExpertSet
from .field.checkpoint import LoadedModel
from .field.path import get_path
from .field.training import TrainConfig, TrainingOutcome, prepare_data, train_field, validation_mask
from .planner import plan
from .requests import FallbackMode, PlanRequest, ReturnMode, Source
from .robots import get_robot

__all__ = ["AggregateConfig", "AggregateOutcome", "FINE_TUNING", "NothingToAggregate", "aggregate", "aggregated_card",
           "check_dataset", "fallback_experts"]

# A fine-tune of trained weights: a tenth of a training's steps at a third of its rate
FINE_TUNING = TrainConfig(steps=4000, learning_rate=1e-4, validate_every=500)


@dataclass(frozen=True)
class AggregateConfig:
    queries: int = 2000
    seed: int = 4242     # the requests' (not the calibration's 12345 nor the benchmark's)
    per_query: int = 4   # fallback trajectories kept per failed request
    unseen_every: int = 2  # every n-th request in a named scene has 2-4 unseen obstacles (0: none)
    repeats: int = 2     # copies of each in the training data (they are few beside the expert data)
    training: TrainConfig = FINE_TUNING


@dataclass(frozen=True)
class AggregateOutcome:
    training: TrainingOutcome
    data: ExpertSet
    record: AggregationRecord


class NothingToAggregate(ValueError):
    """The fallback solved none of the requests the field failed (or it failed none)."""


def _requests(model: LoadedModel, config: AggregateConfig) -> list[PlanRequest]:
    return [replace(r, seed=config.seed + i, num_trajectories=25)
            for i, r in enumerate(calibration_requests(model.card, config.queries, config.seed, config.unseen_every))]


def check_dataset(model: LoadedModel, expert: ExpertSet) -> None:
    """The expert data must be of the field's robot, scene and horizon (ValueError otherwise)."""
    meta = expert.metadata
    if (meta.get("robot"), meta.get("scene"), expert.horizon) != (model.robot, model.scene, model.horizon):
        raise ValueError(f"the dataset ({meta.get('robot')}, scene {meta.get('scene')}, horizon {expert.horizon}) "
                         f"is not the field's ({model.robot}, scene {model.scene}, horizon {model.horizon})")


def fallback_experts(model: LoadedModel, requests: list[PlanRequest], per_query: int,
                     progress: bool = True) -> tuple[list[int], list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]]:
    """The requests the field alone answers with no valid trajectory (their indices), and for
    each of them the fallback's valid trajectories, best first, as (request index, q, dQ/ds,
    d2Q/ds2) at the field's horizon: the answers are asked for at that many waypoints and no
    fixed rate, so they are evenly spaced in time and the phase derivatives are qd T and qdd T^2."""
    from tqdm import tqdm

    requests = [replace(r, length=model.horizon, dt=None) for r in requests]
    failed, solutions = [], []
    for i, request in enumerate(tqdm(requests, desc="field alone", disable=not progress)):
        if plan(model, replace(request, fallback=FallbackMode.NEVER, return_mode=ReturnMode.BEST)).num_valid == 0:
            failed.append(i)
    for i in tqdm(failed, desc="fallback", disable=not progress):
        answer = plan(model, replace(requests[i], fallback=FallbackMode.AUTO, return_mode=ReturnMode.VALID))
        kept = sorted((t for t in answer.trajectories if t.valid and t.source is Source.FALLBACK), key=lambda t: t.cost)
        for t in kept[:per_query]:
            solutions.append((i, t.q, t.qd * t.duration, t.qdd * t.duration ** 2))
    return failed, solutions


def aggregate(model: LoadedModel, expert: ExpertSet, config: AggregateConfig = AggregateConfig(),
              progress: bool = True) -> AggregateOutcome:
    """Fallback solutions for the field's failures, added to `expert` (its training data), and the
    field's weights fine-tuned on the union."""
    check_dataset(model, expert)
    started = time.perf_counter()
    requests = _requests(model, config)
    failed, solutions = fallback_experts(model, requests, config.per_query, progress)
    if not solutions:
        raise NothingToAggregate(f"the field failed {len(failed)} of {len(requests)} requests and the fallback "
                                 "solved none: nothing to aggregate")
    solved = len({s[0] for s in solutions})
    first = int(expert.context.max()) + 1  # new contexts after the expert data's
    rows = [s for s in solutions for _ in range(config.repeats)]
    q = np.stack([r[1] for r in rows]).astype(np.float32)
    data = ExpertSet(
        q=np.concatenate([expert.q, q]), qd=np.concatenate([expert.qd, np.stack([r[2] for r in rows])]),
        qdd=np.concatenate([expert.qdd, np.stack([r[3] for r in rows])]),
        start=np.concatenate([expert.start, q[:, 0]]), goal=np.concatenate([expert.goal, q[:, -1]]),
        context=np.concatenate([expert.context, first + np.array([r[0] for r in rows], dtype=np.int64)]),
        metadata=_metadata(expert.metadata, len(expert) + len(rows), model.id, len(requests), config, failed,
                           solved, len(solutions)))
    robot = get_robot(model.robot)
    card = model.card
    training = config.training
    # the expert data keeps the base training's split (its validation contexts stay unseen); the
    # new contexts all train
    base_split = validation_mask(expert.context, card.training.config.validation_fraction, card.training.config.seed)
    validation = np.concatenate([base_split, np.zeros(len(rows), dtype=bool)])
    prepared = prepare_data(robot, data.q, data.qd, data.qdd, data.context, training, model.normalisation, validation)
    outcome = train_field(robot, prepared, get_path(card.path), training, model.horizon, progress, init=model.network)
    if outcome.normalisation.to_dict() != card.normalisation.to_dict():
        raise RuntimeError("the fine-tune changed the field's normalisation")  # its weights would not fit it
    record = AggregationRecord(base=card.id, base_sha256=card.sha256 or "", queries=len(requests), seed=config.seed,
                               failed=len(failed), solved=solved, added=len(solutions),
                               repeats=config.repeats, time_s=round(time.perf_counter() - started, 1),
                               base_training_command=card.training.command,
                               base_dataset_command=card.dataset.command)
    return AggregateOutcome(outcome, data, record)


def _metadata(base: dict, trajectories: int, model_id: str, queries: int, config: AggregateConfig,
              failed: list[int], solved: int, added: int) -> dict:
    """The aggregated set's metadata: the expert data's, with its counts brought up to date and
    what was added (the expert data's own command under aggregated.base_command)."""
    meta = dict(base, trajectories=trajectories,
                aggregated={"base": model_id, "queries": queries, "seed": config.seed, "failed": len(failed),
                            "solved": solved, "added": added, "repeats": config.repeats,
                            "base_command": base.get("command")})
    meta["counts"] = dict(base.get("counts", {}), trajectories=trajectories)
    for key, extra in (("contexts", len(failed)), ("contexts_solved", solved)):
        if isinstance(base.get(key), int):
            meta[key] = base[key] + extra
    return meta


def aggregated_card(base: ModelCard, outcome: AggregateOutcome, model_id: str, command: str,
                    dataset: DatasetRecord) -> ModelCard:
    """The fine-tuned field's card: the base's robot, scene, path, normalisation and network, the
    aggregated dataset's record, its own training and aggregation records, uncalibrated."""
    return replace(base, id=model_id, dataset=dataset, normalisation=outcome.training.normalisation,
                   training=training_from_metrics(outcome.training.metrics, command),
                   recommended=UNCALIBRATED, aggregation=outcome.record, weights=None, sha256=None)
