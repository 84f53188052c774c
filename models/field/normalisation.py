"""The state normalisation of a motion field (ARCHITECTURE.md §1): positions by the robot's limits,
the phase derivatives by per-axis scales measured on the training set. Part of every card."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

FIELDS = ("lower", "upper", "velocity_scale", "acceleration_scale")


@dataclass(frozen=True, eq=False)
class Normalisation:
    """Positions map [lower, upper] -> [-1, 1]; the phase derivatives of the normalised
    positions are then divided by velocity_scale / acceleration_scale (per axis)."""

    lower: np.ndarray
    upper: np.ndarray
    velocity_scale: np.ndarray
    acceleration_scale: np.ndarray

    def __eq__(self, other: object) -> bool:  # arrays: the generated __eq__ would be ambiguous
        if not isinstance(other, Normalisation):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in FIELDS)

    __hash__ = object.__hash__

    def to_dict(self) -> dict:
        return {k: [float(x) for x in getattr(self, k)] for k in FIELDS}

    @staticmethod
    def from_dict(d: dict) -> "Normalisation":
        return Normalisation(*(np.asarray(d[k], dtype=float) for k in FIELDS))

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
