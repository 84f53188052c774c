"""Array plumbing shared by the verification modules (collision, limits, verify): their
inputs arrive as torch tensors or numpy arrays and are checked in float64 numpy."""
from __future__ import annotations

import numpy as np
import torch


def as_float64(x) -> np.ndarray:
    """A tensor (any device) or array-like as a float64 numpy array."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def batched_paths(q) -> np.ndarray:
    """(L, d) or (N, L, d) positions as float64 (N, L, d)."""
    q = as_float64(q)
    if q.ndim == 2:
        q = q[None]
    if q.ndim != 3:
        raise ValueError(f"expected positions of shape (N, L, d), got {q.shape}")
    return q
