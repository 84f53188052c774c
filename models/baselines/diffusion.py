"""MPD-style diffusion baseline (Carvalho et al., "Motion planning diffusion: learning and
planning of robot motions with diffusion models", IROS 2023).

The same TemporalUNet and the same state X = [Q, Q', Q''] (normalised as in
models.field.checkpoint.Normalisation) as the motion field, trained with MPD's objective
instead: epsilon prediction of a DDPM with K = 25 steps and MPD's exponential beta schedule.
The samples therefore enter the fit -> polish -> verify pipeline unchanged.

Conventions (this module's own; the flow's "t = 0 noise" convention does not apply here):
- k = 0 .. K-1 is the DDPM noise level (k = K-1 the noisiest, as in Ho et al. and MPD);
  the network's time input is k / K.
- Schedule: beta_k = exp(linspace(log beta_start, log beta_end, K)), beta_start = 1e-4,
  beta_end = 1 (MPD's `exponential_beta_schedule`: beta_start * exp(a x) with
  x = linspace(0, K, K), a = log(beta_end / beta_start) / K, the same values). With
  beta_end = 1 the last alpha is 0 and 1 / sqrt(alpha_bar) is infinite; MPD escapes only
  through float32 rounding (its last beta is 0.99999917). Here the betas are computed in
  float64 and clipped to beta_max = 0.999, so alpha_bar_{K-1} = 5.7e-5 (x_{K-1} is N(0, I)
  up to a 0.0075 x signal term).
- Hard conditioning (MPD's apply_hard_conditioning): the endpoint states are known, so they
  are written clean into x_k at every noise level, in training and in sampling (positions =
  normalised start / goal, Q' = Q'' = 0). The training target there is eps = 0 (the endpoint
  "noise" is zero), so the loss has no irreducible term at the ends.
- The predicted x0 is clipped like MPD's clip_denoised: positions to [-1, 1] (the workspace),
  the derivative channels (unit RMS on the training set) to +-derivative_clip.

Sampling modes (`DiffusionMode`):
- PRIOR ("DP"): the plain reverse process, no guidance.
- PRIOR_THEN_GUIDE ("DG"): the prior sample, then `post_guide_steps` gradient steps of the
  task cost on it.
- FULL (MPD): guidance during the last `guide_fraction` of the denoising steps plus
  `noise_free_steps` extra steps at k = 0 without noise (MPD's
  n_diffusion_steps_without_noise = 5). At each guided step the cost gradient is taken on
  the predicted x0 (collision + smoothness, models.sampler.PosteriorField.cost_gradient,
  ARCHITECTURE.md §4), `guide_steps` times, and the accumulated displacement is added to the
  posterior mean before the noise.

Training composes models.field.training: the DDPM forward process is a `DDPMPath` with the
ProbabilityPath interface (sample(noise, data, t) -> x_t, target, network time), so
`flow_matching_loss` is the epsilon-prediction loss and `train_field` trains it as is.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import ClassVar

import numpy as np
import torch

from ..card import DDPM, CheckpointError
from ..field.checkpoint import LoadedModel
from ..field.network import TemporalUNet
from ..field.path import PathSample
from ..field.training import TrainConfig, TrainingData, TrainingOutcome, flow_matching_loss, train_field
from ..requests import Channels
from ..robots import Robot
from ..sampler import Condition, GuidanceWeights, PosteriorField
from ..scenes import ObstacleTensors
from .ddpm_schedule import DDPMSchedule
from .interface import BaselineQuery, TrajectorySampler, UnsupportedQuery, rest_to_rest

__all__ = ["DDPMSchedule", "DDPMPath", "ddpm_loss", "train_ddpm", "ddpm_card_fields", "DiffusionMode",
           "DiffusionSampler", "OBJECTIVE"]

OBJECTIVE = DDPM


def _hard_condition(x: torch.Tensor, ends: torch.Tensor) -> torch.Tensor:
    """x (B, 3d, H) with its waypoints 0 and H-1 replaced by `ends` (B or 1, 3d, 2)."""
    x = x.clone()
    x[..., [0, -1]] = ends.to(x.dtype).expand(x.shape[0], -1, -1)
    return x


@dataclass(frozen=True)
class DDPMPath:
    """The DDPM forward process behind the ProbabilityPath interface: flow time t ~ U[0, 1)
    picks the noise level k = floor(t K) (uniform over the K levels, like MPD's randint), then
    x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) eps with clean endpoints, target eps (0 at the
    endpoints), network time k / K."""

    schedule: DDPMSchedule = field(default_factory=DDPMSchedule)
    name: ClassVar[str] = OBJECTIVE
    order: ClassVar[int] = 1

    def extra_channels(self, dof: int) -> int:
        return 0

    def level(self, t: torch.Tensor) -> torch.Tensor:
        return (t * self.schedule.steps).long().clamp(0, self.schedule.steps - 1)

    def interpolant(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        abar = self.schedule.alphas_cumprod().to(data.device)[self.level(t)].to(data.dtype)[:, None, None]
        x = abar.sqrt() * data + (1.0 - abar).sqrt() * noise
        return _hard_condition(x, data[..., [0, -1]])

    def sample(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> PathSample:
        target = noise.clone()
        target[..., [0, -1]] = 0.0
        k = self.level(t)
        return PathSample(self.interpolant(noise, data, t), target, k.to(data.dtype) / self.schedule.steps)


def ddpm_loss(network: TemporalUNet, x1: torch.Tensor, cond: torch.Tensor, schedule: DDPMSchedule,
              generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-channel epsilon-prediction MSE (3,): position, velocity, acceleration channels."""
    return flow_matching_loss(network, DDPMPath(schedule), x1, cond, generator=generator)


def ddpm_card_fields(schedule: DDPMSchedule) -> dict:
    """What a DDPM checkpoint's card (models.card.ModelCard) says besides the usual fields."""
    return {"objective": OBJECTIVE, "path": OBJECTIVE, "diffusion": schedule}


def train_ddpm(robot: Robot, data: TrainingData, config: TrainConfig, horizon: int, progress: bool = True,
               schedule: DDPMSchedule | None = None) -> TrainingOutcome:
    """models.field.training.train_field with the DDPM forward process as its path (Adam, EMA,
    clipping, per-channel validation on held-out contexts, best EMA weights all shared)."""
    schedule = schedule or DDPMSchedule()
    outcome = train_field(robot, data, DDPMPath(schedule), config, horizon, progress)
    return replace(outcome, metrics={**outcome.metrics, "objective": OBJECTIVE, "path": OBJECTIVE,
                                     "diffusion": schedule.to_dict()})


class DiffusionMode(str, Enum):
    PRIOR = "prior"
    PRIOR_THEN_GUIDE = "prior_then_guide"
    FULL = "full"


@dataclass(frozen=True)
class DiffusionSampler(TrajectorySampler):
    """Samples a DDPM checkpoint (card "objective": "ddpm") in one of three modes.

    guide_step: displacement in normalised units per guidance step at unit weight (the
    collision gradient is one unit-length direction per waypoint, clipped, times
    guidance.collision)."""

    model: LoadedModel
    mode: DiffusionMode = DiffusionMode.PRIOR
    # MPD's own cost weights (its guided fraction is guide_fraction: only cost_gradient is used)
    guidance: GuidanceWeights = GuidanceWeights(collision=1.0, smoothness=0.1)
    guide_step: float = 0.02
    guide_steps: int = 5
    guide_fraction: float = 0.25
    noise_free_steps: int = 5
    post_guide_steps: int = 30
    derivative_clip: float = 5.0

    def __post_init__(self):
        objective = self.model.card.objective
        if objective != OBJECTIVE:
            raise CheckpointError(f"model {self.model.id!r} has objective {objective!r}; DiffusionSampler needs "
                                  f"{OBJECTIVE!r}")
        object.__setattr__(self, "mode", DiffusionMode(self.mode))

    @property
    def name(self) -> str:
        return f"mpd_{self.mode.value}"

    @property
    def schedule(self) -> DDPMSchedule:
        return self.model.card.diffusion  # a ddpm card always has it (models.card.ModelCard)

    def sample(self, query: BaselineQuery) -> Channels:
        model = self.model
        if query.robot.name != model.robot:
            raise UnsupportedQuery(f"model {model.id!r} is for {model.robot!r}, not {query.robot.name!r}")
        if query.horizon != model.horizon:
            raise UnsupportedQuery(f"model {model.id!r} has horizon {model.horizon}, query asks {query.horizon}")
        device, d, batch = model.device, query.robot.dof, query.batch
        norm = model.normalisation
        as_t = lambda v: torch.as_tensor(np.asarray(v, dtype=float), dtype=torch.float32, device=device)
        start_n, goal_n = norm.normalise_positions(as_t(query.start)), norm.normalise_positions(as_t(query.goal))
        ends = torch.zeros(1, 3 * d, 2, device=device)
        ends[0, :d, 0], ends[0, :d, 1] = start_n, goal_n
        condition = Condition(start_n, goal_n, batch)
        obstacles = ObstacleTensors.from_obstacles(query.obstacles, d, device)
        costs = PosteriorField(model, condition, obstacles, query.robot.collision_radius, self.guidance)
        generator = torch.Generator().manual_seed(query.seed)

        x = self._reverse(condition.tensor, ends, costs, batch, d, generator)
        if self.mode is DiffusionMode.PRIOR_THEN_GUIDE:
            x = x + self._guide(x, ends, costs, self.post_guide_steps)
        q, qd, qdd = norm.decode(x)
        return rest_to_rest(Channels(q.double().cpu(), qd.double().cpu(), qdd.double().cpu()), query.start, query.goal)

    def _guide(self, x0: torch.Tensor, ends: torch.Tensor, costs: PosteriorField, steps: int) -> torch.Tensor:
        """Displacement of `steps` cost-gradient steps from x0 (endpoints held)."""
        y = x0
        for _ in range(steps):
            y = _hard_condition(y - self.guide_step * costs.cost_gradient(y), ends)
        return y - x0

    def _reverse(self, cond: torch.Tensor, ends: torch.Tensor, costs: PosteriorField, batch: int, d: int,
                 generator: torch.Generator) -> torch.Tensor:
        schedule = self.schedule
        device = cond.device
        c = {k: v.float().to(device) for k, v in schedule.coefficients().items()}
        K = schedule.steps
        full = self.mode is DiffusionMode.FULL
        guided_below = math.ceil(self.guide_fraction * K) if full else 0  # guide while k < this
        levels = list(reversed(range(K))) + ([0] * self.noise_free_steps if full else [])
        x = torch.randn((batch, 3 * d, self.model.horizon), generator=generator).to(device)
        x = _hard_condition(x, ends)
        for i, k in enumerate(levels):
            t = torch.full((batch,), k / K, device=device)
            with torch.inference_mode():
                eps = self.model.inference_network()(x, t, cond)
            x0 = c["sqrt_recip_abar"][k] * x - c["sqrt_recipm1_abar"][k] * eps
            clip = self.derivative_clip
            x0 = torch.cat([x0[:, :d].clamp(-1.0, 1.0), x0[:, d:].clamp(-clip, clip)], dim=1)
            mean = c["mean_x0"][k] * x0 + c["mean_xk"][k] * x
            if k < guided_below:
                mean = mean + self._guide(x0, ends, costs, self.guide_steps)
            if k > 0 and i < K:  # no noise at the last level and in the extra noise-free steps
                z = torch.randn(x.shape, generator=generator).to(device)
                mean = mean + (0.5 * c["log_variance"][k]).exp() * z
            x = _hard_condition(mean, ends)
        return x
