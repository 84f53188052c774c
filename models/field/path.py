"""Probability paths: how noise and an expert trajectory are mixed at flow time t, the target
the network regresses, and the flow-time ODE the sampler integrates. One time convention:
t = 0 noise, t = 1 data.

Every path keeps the velocity and acceleration channels on the linear path. The position
channel differs (ARCHITECTURE.md §3):
  linear     q_t = (1 - t) e_q + t q1                                 target u = q1 - e_q
  quadratic  q_t = e_q + t e_q' + t^2 c/2,          c = 2(q1 - e_q) - 2 e_q'
  cubic      q_t = e_q + t e_q' + t^2 e_q''/2 + t^3 c/6,  c = 6(q1 - e_q) - 6 e_q' - 3 e_q''
(the paper's interpolants written as Taylor polynomials in t with a constant top derivative
c). A path of order k > 1 carries the flow-time derivatives p = dq_t/dt (and a = d2q_t/dt2)
as extra state channels after [Q, Q', Q'']; the network sees them and predicts c.

A path knows nothing about networks or solvers; training asks it for (x_t, target) and the
sampler asks it for the initial state, the state derivative and the one-step end estimate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch


@dataclass(frozen=True)
class PathSample:
    """x_t: state (B, 3d + extra, H); target: the field to regress at (x_t, t), (B, 3d, H); t: (B,)."""

    x_t: torch.Tensor
    target: torch.Tensor
    t: torch.Tensor


class ProbabilityPath(Protocol):
    name: str
    order: int

    def extra_channels(self, dof: int) -> int: ...

    def sample(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> PathSample: ...

    def interpolant(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> torch.Tensor: ...

    def initial_state(self, noise: torch.Tensor) -> torch.Tensor: ...

    def state_derivative(self, x: torch.Tensor, field: torch.Tensor) -> torch.Tensor: ...

    def endpoint_estimate(self, x: torch.Tensor, field: torch.Tensor, t: float) -> torch.Tensor: ...


def _expand(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t.reshape(-1, *([1] * (like.dim() - 1)))


class PolynomialPath:
    """Position channel of order k (1 linear, 2 quadratic, 3 cubic); Q', Q'' linear.

    Position coefficients c_0 = e_q, c_1 = e_q', c_2 = e_q'' (k = 3 only), c_k = the top
    derivative; state block j (j < k) is d^j q_t / dt^j = sum_{i >= j} t^(i-j)/(i-j)! c_i."""

    def __init__(self, name: str, order: int):
        if order not in (1, 2, 3):
            raise ValueError(f"path order must be 1, 2 or 3, got {order}")
        self.name = name
        self.order = order

    def extra_channels(self, dof: int) -> int:
        return (self.order - 1) * dof

    def _coefficients(self, noise: torch.Tensor, data: torch.Tensor) -> list[torch.Tensor]:
        d = noise.shape[1] // 3
        e = [noise[:, :d], noise[:, d:2 * d], noise[:, 2 * d:]]
        k = self.order
        low = e[:k]  # c_0 .. c_{k-1}
        # c_k from q_1 = sum_i c_i / i!  =  q1
        top = math.factorial(k) * (data[:, :d] - sum(c / math.factorial(i) for i, c in enumerate(low)))
        return low + [top]

    def interpolant(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        d = noise.shape[1] // 3
        tt = _expand(t, data)
        coeffs = self._coefficients(noise, data)
        blocks = [sum(tt ** (i - j) / math.factorial(i - j) * coeffs[i] for i in range(j, self.order + 1))
                  for j in range(self.order)]
        others = (1.0 - tt) * noise[:, d:] + tt * data[:, d:]
        return torch.cat([blocks[0], others, *blocks[1:]], dim=1)

    def target(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        d = noise.shape[1] // 3
        return torch.cat([self._coefficients(noise, data)[-1], data[:, d:] - noise[:, d:]], dim=1)

    def sample(self, noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor) -> PathSample:
        return PathSample(self.interpolant(noise, data, t), self.target(noise, data, t), t)

    def initial_state(self, noise: torch.Tensor) -> torch.Tensor:
        """The state at t = 0 for noise (B, 3d, H): [e_q, e_q', e_q'', then e_q' (, e_q'')]."""
        d = noise.shape[1] // 3
        return torch.cat([noise, noise[:, d:self.order * d]], dim=1)

    def state_derivative(self, x: torch.Tensor, field: torch.Tensor) -> torch.Tensor:
        """d(state)/dt given the network's field (B, 3d, H) at state x."""
        if self.order == 1:
            return field
        d = field.shape[1] // 3
        derivs = x[:, 3 * d:]  # p (, a): dq/dt, then d2q/dt2
        return torch.cat([derivs[:, :d], field[:, d:], derivs[:, d:], field[:, :d]], dim=1)

    def endpoint_estimate(self, x: torch.Tensor, field: torch.Tensor, t: float) -> torch.Tensor:
        """X1_hat (B, 3d, H): the state extrapolated to t = 1 along the current field (a Taylor
        step for the position channel: exact on the path, whose top derivative is constant)."""
        d = field.shape[1] // 3
        h = 1.0 - t
        if self.order == 1:
            return x + h * field
        blocks = [x[:, :d]] + [x[:, (3 + j) * d:(4 + j) * d] for j in range(self.order - 1)]
        q1 = sum(h ** j / math.factorial(j) * b for j, b in enumerate(blocks)) + h ** self.order / math.factorial(self.order) * field[:, :d]
        return torch.cat([q1, x[:, d:3 * d] + h * field[:, d:]], dim=1)


class LinearPath(PolynomialPath):
    """X_t = (1 - t) E + t X_1, target X_1 - E for all three channels (the u, v, w fields:
    u_t = (q1 - q_t)/(1 - t) and likewise for q' and q'')."""

    def __init__(self):
        super().__init__("linear", 1)


PATHS: dict[str, int] = {"linear": 1, "quadratic": 2, "cubic": 3}


def get_path(name: str) -> ProbabilityPath:
    if name == "linear":
        return LinearPath()
    try:
        return PolynomialPath(name, PATHS[name])
    except KeyError:
        raise ValueError(f"unknown path {name!r}; known: {', '.join(PATHS)}") from None
