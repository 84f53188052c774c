"""Few-step sampling by distillation (reflow, ARCHITECTURE.md §3): a trained field (the
teacher) and its sampler map noise to trajectories; a student, started from the teacher's
weights, is trained by flow matching on those coupled (noise, trajectory) pairs. Along a
coupled pair the path is a straight line, so the student's field points from the noise to the
teacher's answer and one Euler step lands where the teacher's several evaluations did.

The pairs need no expert data: contexts are start/goal queries drawn in the card's scene
(`models.queries`, from the distillation's own seed), the teacher samples them unguided with
endpoint inpainting, as the service's sampler does before guidance.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch
from tqdm import tqdm

from .card import FLOW_MATCHING, UNCALIBRATED, DistillationRecord, ModelCard, training_from_metrics
from .field.checkpoint import LoadedModel
from .field.path import LinearPath
from .field.training import TrainConfig, TrainingData, TrainingOutcome, train_field, validation_mask
from .queries import sample_queries
from .registry import RANDOM_SCENE
from .requests import GuidanceWeights, Solver
from .robots import get_robot
from .sampler import SamplingTask, integrate, prepare_task
from .scenes import ObstacleTensors, load_scene

TEACHER_CHUNK = 512  # rows per teacher integration: the network's throughput flattens beyond this


# The student's training: a fine-tune of the teacher's weights (lower rate), half of its flow
# times at the few-step solvers' times; no reversal (a reversed pair is not the teacher's map).
STUDENT_TRAINING = TrainConfig(steps=4000, learning_rate=1e-4, anchor_fraction=0.5, validation_fraction=0.05,
                               validate_every=500, reverse_augment=False)


@dataclass(frozen=True)
class DistillConfig:
    """`contexts` start/goal queries, `per_context` noise draws each, from `seed`; the teacher
    samples with `teacher_solver` and `teacher_steps` (default: its card's recommendation); the
    student trains with `training`, whose network fields and seed are replaced by the teacher's
    network and this `seed`."""

    contexts: int = 4000
    per_context: int = 8
    seed: int = 0
    teacher_solver: Solver | None = None
    teacher_steps: int | None = None
    training: TrainConfig = STUDENT_TRAINING

    def __post_init__(self):
        t = self.training
        if min(self.contexts, self.per_context, t.steps, t.batch_size, t.validate_every) < 1:
            raise ValueError("contexts, per_context, steps, batch_size and validate_every must be at least 1")
        if not t.learning_rate > 0:
            raise ValueError(f"the learning rate must be positive, got {t.learning_rate}")
        if not 0.0 <= t.anchor_fraction <= 1.0 or not 0.0 <= t.validation_fraction < 1.0:
            raise ValueError("anchor_fraction must lie in [0, 1] and validation_fraction in [0, 1)")
        if t.reverse_augment:
            raise ValueError("a distilled student trains without reversal: a reversed pair is not the teacher's map")
        if self.teacher_steps is not None and self.teacher_steps < 1:
            raise ValueError("teacher_steps must be at least 1")


@dataclass(frozen=True)
class TeacherPairs:
    """Noise (N, 3d, H), the teacher's trajectory from it (N, 3d, H, normalised), the
    condition (N, 2d) and the context index (N,) of every pair."""

    noise: torch.Tensor
    data: torch.Tensor
    cond: torch.Tensor
    context: np.ndarray


@dataclass(frozen=True)
class DistillOutcome:
    training: TrainingOutcome
    record: DistillationRecord


def check_teacher(model: LoadedModel) -> None:
    """What distillation can take as a teacher: a point robot's flow-matching card on the linear
    path (the queries are drawn in a point robot's scene; the pairs couple that path's noise and
    data). ValueError otherwise."""
    if model.card.objective != FLOW_MATCHING:
        raise ValueError(f"{model.id!r} is a {model.card.objective!r} card; distillation needs a flow-matching teacher")
    if model.path != "linear":
        raise ValueError(f"distillation couples the linear path's noise and data; {model.id!r} uses {model.path!r}")
    if not get_robot(model.robot).is_point:
        raise ValueError(f"distillation draws point-robot queries; {model.robot!r} is not a point robot")


def distillation_contexts(model: LoadedModel, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` (start, goal) queries (physical, (count, d) each) in the card's scene, or in free
    space for a scene-agnostic prior."""
    check_teacher(model)
    robot = get_robot(model.robot)
    obstacles = () if model.scene in (None, RANDOM_SCENE) else tuple(load_scene(model.scene).obstacles)
    queries = sample_queries(robot, obstacles, count, seed)
    return np.stack([q.start for q in queries]), np.stack([q.goal for q in queries])


def teacher_pairs(model: LoadedModel, starts: np.ndarray, goals: np.ndarray, per_context: int, solver: Solver,
                  steps: int, seed: int, progress: bool = True) -> TeacherPairs:
    """The teacher's unguided, inpainted samples: `per_context` per (start, goal), on the CPU.
    The sampler's own task (`sampler.prepare_task`: noise, `Condition`, inpainting) with a start
    and goal per row and no guidance, over a chunk of contexts at a time, keeping each noise."""
    check_teacher(model)
    no_obstacles = ObstacleTensors.from_obstacles((), len(starts[0]), model.device)
    unguided = GuidanceWeights(collision=0.0)
    starts, goals = np.repeat(starts, per_context, axis=0), np.repeat(goals, per_context, axis=0)
    context = np.repeat(np.arange(len(starts) // per_context), per_context)
    generator = torch.Generator().manual_seed(seed)
    noise_parts, data_parts, cond_parts = [], [], []
    for lo in tqdm(range(0, len(starts), TEACHER_CHUNK), desc="teacher", disable=not progress, dynamic_ncols=True):
        rows = slice(lo, lo + TEACHER_CHUNK)
        task = SamplingTask(starts[rows], goals[rows], len(starts[rows]), no_obstacles, 0.0, unguided, generator)
        field, project, x0, noise = prepare_task(model, task)
        final = integrate(field, x0, steps, solver, project).final
        noise_parts.append(noise.cpu())
        data_parts.append(final.cpu().clone())
        cond_parts.append(field.cond.cpu())
    return TeacherPairs(torch.cat(noise_parts), torch.cat(data_parts), torch.cat(cond_parts), context)


def split_pairs(pairs: TeacherPairs, model: LoadedModel, validation_fraction: float, seed: int) -> TrainingData:
    """Train/validation split by context (validation contexts never trained on), as the
    expert data's (models.field.training.validation_mask)."""
    is_val = torch.as_tensor(validation_mask(pairs.context, validation_fraction, seed))
    pick = lambda mask: (pairs.data[mask].contiguous(), pairs.cond[mask].contiguous(), pairs.noise[mask].contiguous())
    (tx, tc, tn), (vx, vc, vn) = pick(~is_val), pick(is_val)
    return TrainingData(tx, tc, vx, vc, model.normalisation, train_noise=tn, val_noise=vn)


def distill(model: LoadedModel, config: DistillConfig = DistillConfig(), progress: bool = True) -> DistillOutcome:
    """The student of `model`: teacher pairs, then a fine-tune of the teacher's weights on them."""
    started = time.perf_counter()
    rec = model.card.recommended
    solver = config.teacher_solver or rec.solver
    steps = config.teacher_steps or rec.steps
    starts, goals = distillation_contexts(model, config.contexts, config.seed)
    pairs = teacher_pairs(model, starts, goals, config.per_context, solver, steps, config.seed, progress)
    data = split_pairs(pairs, model, config.training.validation_fraction, config.seed)
    outcome = train_field(get_robot(model.robot), data, LinearPath(), replace(config.training, seed=config.seed),
                          model.horizon, progress, init=model.network)
    card = model.card
    record = DistillationRecord(
        teacher=card.id, teacher_sha256=card.sha256 or "", teacher_solver=solver.value, teacher_steps=steps,
        contexts=config.contexts, per_context=config.per_context, pairs=len(pairs.noise), seed=config.seed,
        time_s=round(time.perf_counter() - started, 1), teacher_training_command=card.training.command,
        teacher_dataset_command=card.dataset.command)
    return DistillOutcome(outcome, record)


def student_card(teacher: ModelCard, outcome: DistillOutcome, model_id: str, command: str) -> ModelCard:
    """The student's card: the teacher's robot, scene, normalisation, network and dataset (the
    data behind the teacher), its own training and distillation records, uncalibrated."""
    return replace(teacher, id=model_id, training=training_from_metrics(outcome.training.metrics, command),
                   recommended=UNCALIBRATED, distillation=outcome.record, weights=None, sha256=None)
