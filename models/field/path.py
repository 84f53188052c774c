"""Probability paths: how noise and an expert trajectory are mixed at flow time t, and the
target the network regresses. One time convention: t = 0 noise, t = 1 data.

A path knows nothing about networks or solvers; training asks it for (x_t, target) and the
sampler integrates whatever field the network learned.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch


@dataclass(frozen=True)
class PathSample:
    """x_t: interpolant (B, C, H); target: the field to regress at (x_t, t), (B, C, H); t: (B,)."""

    x_t: torch.Tensor
    target: torch.Tensor
    t: torch.Tensor


class ProbabilityPath(Protocol):
    name: str

    def sample(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> PathSample: ...

    def interpolant(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> torch.Tensor: ...


def _expand(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t.reshape(-1, *([1] * (like.dim() - 1)))


class LinearPath:
    """X_t = (1 - t) E + t X_1, target X_1 - E for all three channels (the u, v, w fields:
    u_t = (q1 - q_t)/(1 - t) and likewise for q' and q'')."""

    name = "linear"

    def interpolant(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        tt = _expand(t, data)
        return (1.0 - tt) * noise + tt * data

    def target(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return data - noise

    def sample(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> PathSample:
        return PathSample(self.interpolant(noise, data, t), self.target(noise, data, t), t)


PATHS: dict[str, type] = {"linear": LinearPath}


def get_path(name: str) -> ProbabilityPath:
    try:
        return PATHS[name]()
    except KeyError:
        raise ValueError(f"unknown path {name!r}; known: {', '.join(PATHS)}") from None
