"""Training of the motion field: a thin driver composing the dataset, the probability path
and the network (ARCHITECTURE.md §3). AdamW (one-cycle schedule), EMA of the weights, gradient clipping, validation loss
per channel on held-out contexts, best EMA checkpoint kept, deterministic seed."""
from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from tqdm import tqdm

from ..robots import Robot
from .normalisation import Normalisation
from .network import NetworkConfig, TemporalUNet, parameter_count
from .path import ProbabilityPath

CHANNELS = ("position", "velocity", "acceleration")
ENDPOINT_WEIGHT_FLOOR = 0.1
# The flow times at which the few-step solvers evaluate the field (one Euler step: 0; two Euler
# steps or one midpoint step: 0 and 0.5): a distilled student draws a share of its training times here.
FEW_STEP_TIMES = (0.0, 0.5)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 128
    learning_rate: float = 3e-4
    weight_decay: float = 0.0
    ema_decay: float = 0.995
    grad_clip: float = 1.0
    validation_fraction: float = 0.1
    validate_every: int = 250
    seed: int = 0
    reverse_augment: bool = True
    base_channels: int = 24
    channel_mults: tuple[int, ...] = (1, 2, 4)
    output: str = "velocity"
    # share of training times drawn from FEW_STEP_TIMES instead of uniformly (distillation)
    anchor_fraction: float = 0.0


@dataclass(frozen=True)
class TrainingData:
    """Normalised states X (N, 3d, H) and conditions c (N, 2d), split by context. With
    `train_noise`/`val_noise` (the noise each state was drawn from, models.distill) the pairs
    are coupled: the path joins each state to its own noise instead of a fresh draw."""

    train_x: torch.Tensor
    train_c: torch.Tensor
    val_x: torch.Tensor
    val_c: torch.Tensor
    normalisation: Normalisation
    train_noise: torch.Tensor | None = None
    val_noise: torch.Tensor | None = None


def channel_scales(values: np.ndarray) -> np.ndarray:
    """Per-axis RMS of a phase-derivative channel (N, H, d) -> (d,), floored away from zero."""
    return np.maximum(np.sqrt((values.astype(np.float64) ** 2).mean(axis=(0, 1))), 1e-3)


def validation_mask(context: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Which rows (N,) belong to the validation contexts: `fraction` of the distinct contexts (at
    least one when asked for any and there are two or more), drawn with `seed`."""
    rng = np.random.default_rng(seed)
    contexts = np.unique(context)
    n_val = max(1, int(round(fraction * len(contexts)))) if fraction > 0 and len(contexts) > 1 else 0
    val_contexts = rng.choice(contexts, size=n_val, replace=False) if n_val else np.array([], dtype=context.dtype)
    return np.isin(context, val_contexts)


def prepare_data(robot: Robot, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, context: np.ndarray,
                 config: TrainConfig, normalisation: Normalisation | None = None,
                 validation: np.ndarray | None = None) -> TrainingData:
    """Split by context (validation contexts never seen in training; `validation` (N,) bool
    gives the split, else `validation_mask`), optionally add the reversed trajectories, measure
    channel scales on the training split (or keep the given `normalisation`: a fine-tune's,
    whose weights were trained in it), encode."""
    is_val = validation if validation is not None else validation_mask(context, config.validation_fraction, config.seed)

    def split(mask: np.ndarray):
        parts = [q[mask], qd[mask], qdd[mask]]
        if config.reverse_augment:
            # Reversal: swap start and goal, reverse Q and Q'', reverse and negate Q'.
            parts = [np.concatenate([parts[0], parts[0][:, ::-1]]),
                     np.concatenate([parts[1], -parts[1][:, ::-1]]),
                     np.concatenate([parts[2], parts[2][:, ::-1]])]
        return parts

    train, val = split(~is_val), split(is_val)
    half = 0.5 * (robot.upper - robot.lower)
    norm = normalisation if normalisation is not None else Normalisation(robot.lower.astype(float), robot.upper.astype(float),
                                          channel_scales(train[1] / half), channel_scales(train[2] / half))

    def encode(parts):
        tq, tqd, tqdd = (torch.as_tensor(np.ascontiguousarray(p), dtype=torch.float32) for p in parts)
        x = norm.encode(tq, tqd, tqdd)
        cond = torch.cat([x[:, :robot.dof, 0], x[:, :robot.dof, -1]], dim=1)
        return x.contiguous(), cond.contiguous()

    tx, tc = encode(train)
    vx, vc = encode(val) if len(val[0]) else (tx[:0], tc[:0])
    return TrainingData(tx, tc, vx, vc, norm)


def flow_matching_loss(network: TemporalUNet, path: ProbabilityPath, x1: torch.Tensor, cond: torch.Tensor,
                       generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None, t: torch.Tensor | None = None) -> torch.Tensor:
    """Per-channel mean squared error (3,) of the predicted field against the path's target."""
    if noise is None:
        noise = torch.randn(x1.shape, generator=generator, dtype=x1.dtype)
    if t is None:
        t = torch.rand(x1.shape[0], generator=generator, dtype=x1.dtype)
    sample = path.sample(noise, x1, t)
    if network.config.output == "endpoint_spline":
        # ||f - (X1 - E)||^2 = ||X1_hat - X1||^2 / (1 - t)^2: the same loss, its weight capped
        # near t = 1 where it would otherwise grow without bound. Only the position channel is
        # trained: X1_hat's Q' and Q'' are its phase derivatives, and their (much larger) errors
        # otherwise drown the position error and train the head to draw flat curves.
        weight = (1.0 - sample.t).clamp(min=ENDPOINT_WEIGHT_FLOOR).pow(-2)[:, None, None]
        err = (network.predict_endpoint(sample.x_t, sample.t, cond) - x1).pow(2) * weight
        d = x1.shape[1] // 3
        per_channel = torch.stack([err[:, i * d:(i + 1) * d].mean() for i in range(3)])
        return per_channel * torch.tensor([1.0, 0.0, 0.0]) + per_channel.detach() * torch.tensor([0.0, 1.0, 1.0])
    else:
        err = (network(sample.x_t, sample.t, cond) - sample.target).pow(2)
    d = x1.shape[1] // 3
    return torch.stack([err[:, i * d:(i + 1) * d].mean() for i in range(3)])


@dataclass(frozen=True)
class TrainingOutcome:
    network: TemporalUNet  # best EMA weights
    normalisation: Normalisation
    metrics: dict


def flow_times(count: int, config: TrainConfig, generator: torch.Generator) -> torch.Tensor:
    """Training flow times (count,): uniform, a share `anchor_fraction` at FEW_STEP_TIMES."""
    t = torch.rand(count, generator=generator)
    if config.anchor_fraction > 0:
        anchored = torch.rand(count, generator=generator) < config.anchor_fraction
        pick = torch.randint(0, len(FEW_STEP_TIMES), (count,), generator=generator)
        t = torch.where(anchored, torch.tensor(FEW_STEP_TIMES)[pick], t)
    return t


def train_field(robot: Robot, data: TrainingData, path: ProbabilityPath, config: TrainConfig,
                horizon: int, progress: bool = True, init: TemporalUNet | None = None) -> TrainingOutcome:
    """Train a field from scratch, or fine-tune a copy of `init` on the CPU (its architecture,
    which the recorded config then states: a distilled student starts from its teacher, an
    aggregated field from itself; the caller's network stays where it is)."""
    if init is not None:
        net = init.config
        config = replace(config, base_channels=net.base_channels, channel_mults=tuple(net.channel_mults),
                         output=net.output)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    if init is not None:
        network = copy.deepcopy(init).cpu().requires_grad_(True)
    else:
        net_config = NetworkConfig(dof=robot.dof, horizon=horizon, base_channels=config.base_channels,
                                   channel_mults=tuple(config.channel_mults), output=config.output,
                                   spline_ctrl=min(32, horizon // 2),
                                   extra_input_channels=path.extra_channels(robot.dof))
        network = TemporalUNet(net_config)
        network.set_channel_scales(data.normalisation.velocity_scale, data.normalisation.acceleration_scale)
    ema = copy.deepcopy(network).requires_grad_(False)
    optimiser = torch.optim.AdamW(network.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate,
                                                   total_steps=config.steps, pct_start=0.05)
    # Fixed validation noise and times so checkpoints are compared on the same draws.
    val_gen = torch.Generator().manual_seed(config.seed + 1)
    val_noise = data.val_noise if data.val_noise is not None else torch.randn(data.val_x.shape, generator=val_gen)
    val_t = flow_times(data.val_x.shape[0], config, val_gen)

    def validate(model: TemporalUNet) -> list[float]:
        if not len(data.val_x):
            return [float("nan")] * 3
        model.eval()
        with torch.no_grad():
            losses = torch.zeros(3)
            for i in range(0, len(data.val_x), 512):
                sl = slice(i, i + 512)
                losses += flow_matching_loss(model, path, data.val_x[sl], data.val_c[sl],
                                             noise=val_noise[sl], t=val_t[sl]) * len(data.val_x[sl])
        return (losses / len(data.val_x)).tolist()

    history, best = [], {"total": float("inf")}
    best_state = copy.deepcopy(ema.state_dict())
    started = time.perf_counter()
    n = len(data.train_x)
    bar = tqdm(range(1, config.steps + 1), desc="train", disable=not progress, dynamic_ncols=True)
    running = None
    for step in bar:
        network.train()
        idx = torch.randint(0, n, (config.batch_size,), generator=generator)
        noise = data.train_noise[idx] if data.train_noise is not None else None
        # without anchors the times are drawn inside, after the noise: seeded runs as before
        t = flow_times(config.batch_size, config, generator) if config.anchor_fraction > 0 else None
        losses = flow_matching_loss(network, path, data.train_x[idx], data.train_c[idx], generator=generator,
                                    noise=noise, t=t)
        loss = losses.sum()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(network.parameters(), config.grad_clip)
        optimiser.step()
        schedule.step()
        with torch.no_grad():
            decay = min(config.ema_decay, (1 + step) / (10 + step))
            for pe, p in zip(ema.parameters(), network.parameters()):
                pe.lerp_(p, 1.0 - decay)
            for be, b in zip(ema.buffers(), network.buffers()):
                be.copy_(b)
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        if step % config.validate_every == 0 or step == config.steps:
            val = validate(ema)
            total = float(np.nansum(val))
            history.append({"step": step, "train": running, "val": dict(zip(CHANNELS, val))})
            if total < best["total"] or not len(data.val_x):  # no validation data: the latest weights
                best = {"total": total, "step": step, "val": dict(zip(CHANNELS, val))}
                best_state = copy.deepcopy(ema.state_dict())
            bar.set_postfix(train=f"{running:.4f}", val=f"{total:.4f}", best=best["step"])
    ema.load_state_dict(best_state)
    ema.eval()
    metrics = {
        "parameters": parameter_count(ema),
        "train_size": n,
        "val_size": len(data.val_x),
        "time_s": round(time.perf_counter() - started, 1),
        "best_step": best.get("step"),
        "val_loss": best.get("val"),
        "final_train_loss": running,
        "history": history,
        "config": asdict(config),
    }
    return TrainingOutcome(ema, data.normalisation, metrics)
