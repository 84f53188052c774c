"""The motion field: a 1-D temporal U-Net over the H waypoints predicting the u, v, w fields
for the position, velocity and acceleration channels at once (ARCHITECTURE.md §3)."""
from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class NetworkConfig:
    dof: int
    horizon: int = 64
    base_channels: int = 24
    channel_mults: tuple[int, ...] = (1, 2, 4)
    embed_dim: int = 64
    kernel_size: int = 5
    groups: int = 8
    # "velocity": the U-Net output is the field [u, v, w] itself. "endpoint_spline": the U-Net
    # predicts the end point X1 as a quintic spline (positions through `spline_ctrl` control
    # points, Q' and Q'' its phase derivatives) and the field is (X1_hat - X_t) / (1 - t),
    # the paper's conditional fields; samples are smooth and consistent by construction.
    output: str = "velocity"
    spline_ctrl: int = 32
    # flow-time derivative channels of a higher-order path (models.field.path), fed to the
    # network after [Q, Q', Q'']; the output stays the 3d field
    extra_input_channels: int = 0

    @property
    def state_channels(self) -> int:
        return 3 * self.dof

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "NetworkConfig":
        d = dict(d)
        d["channel_mults"] = tuple(d["channel_mults"])
        return NetworkConfig(**d)


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / (half - 1))
        args = 1000.0 * t[:, None] * freqs[None]  # flow time in [0, 1] spread over the frequencies
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Mish(nn.Module):
    """Mish, x * tanh(softplus(x)), as x * n / (n + 2) with n = e^x (e^x + 2) (the same function:
    tanh(log(1 + e^x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1)), in place without autograd. On
    this CPU torch's Mish took ~330 us a call at a request's sizes, a quarter of the network's
    time; this takes ~80 us and agrees within float32 rounding (1e-6 for |x| < 10, 2e-5 at
    |x| ~ 100). Where autograd records (training), torch's."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            return nn.functional.mish(x)
        e = x.clamp(max=20.0).exp_()    # beyond 20, n / (n + 2) is 1 in float32 (and e^x would overflow)
        n = (e + 2.0).mul_(e)
        return n.div_(n + 2.0).mul_(x)


class ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), Mish())


class ResidualBlock(nn.Module):
    """Two conv blocks; the (time, condition) embedding is added between them."""

    def __init__(self, c_in: int, c_out: int, embed_dim: int, kernel: int, groups: int):
        super().__init__()
        self.first = ConvBlock(c_in, c_out, kernel, groups)
        self.second = ConvBlock(c_out, c_out, kernel, groups)
        self.embed = nn.Sequential(Mish(), nn.Linear(embed_dim, c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = self.first(x) + self.embed(emb)[:, :, None]
        return self.second(h) + self.skip(x)


class TemporalUNet(nn.Module):
    """f_theta(X_t, t, c): X_t (B, 3d + extra, H), t (B,), c = normalised [start, goal] (B, 2d) -> (B, 3d, H)."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        e = config.embed_dim
        self.time_embed = nn.Sequential(SinusoidalEmbedding(e), nn.Linear(e, 2 * e), Mish(), nn.Linear(2 * e, e))
        self.cond_embed = nn.Sequential(nn.Linear(2 * config.dof, 2 * e), Mish(), nn.Linear(2 * e, e))
        widths = [config.base_channels * m for m in config.channel_mults]
        k, g = config.kernel_size, config.groups
        self.inp = nn.Conv1d(config.state_channels + config.extra_input_channels, widths[0], k, padding=k // 2)
        self.down = nn.ModuleList()
        c = widths[0]
        for i, w in enumerate(widths):
            last = i == len(widths) - 1
            self.down.append(nn.ModuleList([
                ResidualBlock(c, w, e, k, g),
                nn.Identity() if last else nn.Conv1d(w, w, 3, stride=2, padding=1),
            ]))
            c = w
        self.mid = ResidualBlock(c, c, e, k, g)
        self.up = nn.ModuleList()
        for i, w in reversed(list(enumerate(widths[:-1]))):
            self.up.append(nn.ModuleList([
                nn.ConvTranspose1d(c, c, 4, stride=2, padding=1),
                ResidualBlock(c + w, w, e, k, g),
            ]))
            c = w
        self.out = nn.Sequential(ConvBlock(c, c, k, g), nn.Conv1d(c, config.state_channels, 1))
        if config.output not in ("velocity", "endpoint_spline"):
            raise ValueError(f"unknown network output {config.output!r}")
        if config.output == "endpoint_spline" and config.extra_input_channels:
            raise ValueError("the endpoint_spline output works with the linear path only")
        if config.output == "endpoint_spline":
            from ..splines import rest_to_rest_projection

            basis, pinv_free, head, tail = rest_to_rest_projection(config.horizon, config.spline_ctrl)
            as_f = lambda a: torch.as_tensor(a, dtype=torch.float32)
            self.register_buffer("spline_basis", as_f(basis))  # (3, H, n): S, S', S'' per control point
            self.register_buffer("spline_pinv_free", as_f(pinv_free))  # (n - 6, H)
            self.register_buffer("spline_ends", as_f(np.stack([head, tail])))  # (2, H)
            # channel scales of the normalisation (set by training, saved with the weights)
            self.register_buffer("channel_scales", torch.ones(2, config.dof))

    def set_channel_scales(self, velocity_scale, acceleration_scale) -> None:
        if self.config.output == "endpoint_spline":
            self.channel_scales.copy_(torch.as_tensor(np.stack([velocity_scale, acceleration_scale]),
                                                      dtype=self.channel_scales.dtype))

    #: the field is (X1_hat - X_t) / max(1 - t, this): exact up to t = 0.98, finite at t = 1
    FLOW_TIME_FLOOR = 0.02

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if self.config.output == "velocity":
            return self._unet(x, t, cond)
        x1 = self.predict_endpoint(x, t, cond)
        return (x1 - x) / (1.0 - t).clamp(min=self.FLOW_TIME_FLOOR)[:, None, None]

    def predict_endpoint(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """X1_hat (B, 3d, H): a rest-to-rest quintic from the condition's start to its goal
        (first and last three control points pinned there), its interior control points the
        least-squares fit of the U-Net's position output; Q' and Q'' are its derivatives."""
        d = self.config.dof
        raw = self._unet(x, t, cond)[:, :d]  # positions (B, d, H)
        start, goal = cond[:, :d, None], cond[:, d:, None]
        fixed = start * self.spline_ends[0] + goal * self.spline_ends[1]  # pinned control points' part
        free = (raw - fixed) @ self.spline_pinv_free.T  # (B, d, n - 6)
        control = torch.cat([start.expand(-1, -1, 3), free, goal.expand(-1, -1, 3)], dim=-1)  # (B, d, n)
        b0, b1, b2 = self.spline_basis
        vs, acs = self.channel_scales[0][None, :, None], self.channel_scales[1][None, :, None]
        return torch.cat([control @ b0.T, control @ b1.T / vs, control @ b2.T / acs], dim=1)

    def _unet(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        emb = self.time_embed(t) + self.cond_embed(cond)
        h = self.inp(x)
        skips = []
        for block, downsample in self.down:
            h = block(h, emb)
            skips.append(h)
            h = downsample(h)
        h = self.mid(h, emb)
        skips.pop()  # the deepest level feeds the middle block directly
        for upsample, block in self.up:
            h = upsample(h)
            h = block(torch.cat([h, skips.pop()], dim=1), emb)
        return self.out(h)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def inference_module(network: TemporalUNet, rows: int) -> nn.Module:
    """The network traced at (rows, C, H) and frozen (TorchScript) for inference: freezing folds
    the weights into the graph as constants and applies TorchScript's inference passes. On the
    dev CPU one call at a request's 32 rows took ~12 ms instead of ~17 (measured, eager with
    this Mish), with the same bits at every batch size (tests/test_network.py). The
    network has no shape-dependent control flow, so the trace holds for any rows. TorchScript
    is deprecated in favour of torch.compile, which measured slower here (~21 ms a call, after
    ~25 s of compilation per model and shape), so its warnings are silenced, as is the tracer's
    about group_norm's input-size check (a check, not data flow)."""
    config = network.config
    device = next(network.parameters()).device
    x = torch.zeros((rows, config.state_channels + config.extra_input_channels, config.horizon), device=device)
    t = torch.full((rows,), 0.5, device=device)
    cond = torch.zeros((rows, 2 * config.dof), device=device)
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.freeze(torch.jit.trace(network.eval(), (x, t, cond), check_trace=False))
