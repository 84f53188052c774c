"""The DDPM noise schedule of the diffusion baseline (models.baselines.diffusion), on its own
so that a model card (models.card) can hold it without importing the sampler."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class DDPMSchedule:
    """Exponential beta schedule (MPD) with its DDPM coefficients, float64, each (steps,)."""

    steps: int = 25
    beta_start: float = 1e-4
    beta_end: float = 1.0
    beta_max: float = 0.999

    def betas(self) -> torch.Tensor:
        b = torch.exp(torch.linspace(math.log(self.beta_start), math.log(self.beta_end), self.steps,
                                     dtype=torch.float64))
        return b.clamp(max=self.beta_max)

    def alphas_cumprod(self) -> torch.Tensor:
        return torch.cumprod(1.0 - self.betas(), dim=0)

    def coefficients(self) -> dict[str, torch.Tensor]:
        """x0 from eps, the posterior q(x_{k-1} | x_k, x0) mean coefficients and log variance."""
        betas = self.betas()
        abar = torch.cumprod(1.0 - betas, dim=0)
        abar_prev = torch.cat([abar.new_ones(1), abar[:-1]])
        variance = betas * (1.0 - abar_prev) / (1.0 - abar)
        return {
            "sqrt_recip_abar": abar.rsqrt(),
            "sqrt_recipm1_abar": (1.0 / abar - 1.0).sqrt(),
            "mean_x0": betas * abar_prev.sqrt() / (1.0 - abar),
            "mean_xk": (1.0 - abar_prev) * (1.0 - betas).sqrt() / (1.0 - abar),
            "log_variance": variance.clamp(min=1e-20).log(),
        }

    def to_dict(self) -> dict:
        return {"schedule": "exponential", "steps": self.steps, "beta_start": self.beta_start,
                "beta_end": self.beta_end, "beta_max": self.beta_max}

    @staticmethod
    def from_dict(d: dict) -> "DDPMSchedule":
        """The inverse of to_dict; a key it does not know (or lacks) is an error, not a default."""
        keys = {"schedule", "steps", "beta_start", "beta_end", "beta_max"}
        unknown, missing = sorted(set(d) - keys), sorted(keys - set(d))
        if unknown or missing:
            raise ValueError(f"unknown key {unknown[0]!r}" if unknown else f"missing key {missing[0]!r}")
        if d["schedule"] != "exponential":
            raise ValueError(f"unknown beta schedule {d['schedule']!r}")
        return DDPMSchedule(int(d["steps"]), float(d["beta_start"]), float(d["beta_end"]), float(d["beta_max"]))
