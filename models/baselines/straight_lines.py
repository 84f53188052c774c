"""The no-network control (ARCHITECTURE.md §5): straight lines from start to goal with random
lateral bends, as rest-to-rest quintic splines, sent through the same fit -> polish -> time
-> verify pipeline as the learned samples. A learned prior that does not beat this has not
earned its place."""
from __future__ import annotations

import numpy as np
import torch

from ..requests import Channels
from ..splines import via_point_operators


def bent_lines(start: np.ndarray, goal: np.ndarray, count: int, horizon: int = 64, n_via: int = 6,
               bend: float = 0.3, generator: np.random.Generator | None = None) -> Channels:
    """`count` rest-to-rest splines through via-points on the start-goal line, each moved by
    Gaussian noise of std `bend` x the start-goal distance (one bent line is kept straight)."""
    rng = generator or np.random.default_rng()
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    nodes = np.linspace(0.0, 1.0, n_via + 2)[None, :, None]
    via = np.repeat((start + nodes * (goal - start))[0][None], count, axis=0)  # (count, n_via+2, d)
    scale = bend * np.linalg.norm(goal - start)
    # a smooth bend: one random displacement per line, shaped like sin(pi s), plus small wiggles
    offsets = rng.normal(0.0, scale, size=(count, 1, start.size)) * np.sin(np.pi * nodes)
    offsets += rng.normal(0.0, 0.25 * scale, size=(count, n_via + 2, start.size)) * np.sin(np.pi * nodes)
    offsets[0] = 0.0
    via = via + offsets
    d0, d1, d2 = via_point_operators(n_via, horizon)
    ev = lambda m: torch.as_tensor(np.einsum("lk,nkd->nld", m, via), dtype=torch.float64)
    return Channels(ev(d0), ev(d1), ev(d2))
