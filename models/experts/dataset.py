"""The expert dataset record (ARCHITECTURE.md §2): ExpertSet, its .npz file, and a summary."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..splines import via_point_operators

__all__ = ["ExpertSet", "summary", "FORMAT_VERSION"]

FORMAT_VERSION = 1


@dataclass(frozen=True)
class ExpertSet:
    """Expert trajectories of one (robot, scene).

    q, qd, qdd: (N, H, d) float32 positions and phase derivatives dQ/ds, d2Q/ds2
                (s_k = k / (H - 1) in [0, 1]); rest to rest: qd = qdd = 0 at both ends.
    start, goal: (N, d) float32, equal to q[:, 0] and q[:, -1].
    context:    (N,) int64 index of the (start, goal) context the trajectory solves (its
                index among all contexts drawn, solved or not).
    metadata:   JSON-serialisable dict: robot, scene, horizon, seed, n_via, contexts,
                contexts_solved, per_context, counts, noise, code_version, created, config,
                and for scene "random" the obstacles of every context (context_obstacles).
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    context: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.q.shape[1])

    @property
    def dim(self) -> int:
        return int(self.q.shape[2])

    def save(self, path) -> None:
        """One compressed .npz at exactly `path`; metadata as a one-element JSON string
        array, so that `np.load(path, allow_pickle=False)` reads everything."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            np.savez_compressed(
                fh, q=self.q.astype(np.float32), qd=self.qd.astype(np.float32), qdd=self.qdd.astype(np.float32),
                start=self.start.astype(np.float32), goal=self.goal.astype(np.float32),
                context=self.context.astype(np.int64),
                metadata=np.array([json.dumps(self.metadata, sort_keys=True)]),
                format_version=np.array([FORMAT_VERSION], dtype=np.int64))

    @staticmethod
    def load(path) -> "ExpertSet":
        with np.load(Path(path), allow_pickle=False) as z:
            version = int(z["format_version"][0]) if "format_version" in z.files else FORMAT_VERSION
            if version != FORMAT_VERSION:
                raise ValueError(f"{path}: expert-set format {version}, expected {FORMAT_VERSION}")
            return ExpertSet(q=z["q"], qd=z["qd"], qdd=z["qdd"], start=z["start"], goal=z["goal"],
                             context=z["context"], metadata=json.loads(str(z["metadata"][0])))

    def reversed(self) -> "ExpertSet":
        """The same motions run backwards: s -> 1 - s, so Q and Q'' reverse, Q' reverses
        and changes sign; start and goal swap."""
        meta = dict(self.metadata)
        meta["reversed"] = not bool(meta.get("reversed", False))
        return ExpertSet(q=self.q[:, ::-1].copy(), qd=-self.qd[:, ::-1].copy(), qdd=self.qdd[:, ::-1].copy(),
                         start=self.goal.copy(), goal=self.start.copy(), context=self.context.copy(), metadata=meta)

    def at_horizon(self, horizon: int) -> "ExpertSet":
        """The same splines sampled at `horizon` waypoints. Every expert is the interpolating
        quintic through its (n_via + 2) via-points, so the via-points are recovered exactly by
        least squares from the stored samples and re-evaluated (ARCHITECTURE.md §2)."""
        if horizon == self.horizon:
            return self
        n_via = int(self.metadata.get("n_via", 0))
        if n_via < 1 or n_via + 2 > self.horizon:
            raise ValueError(f"cannot resample: the dataset's metadata has no usable n_via ({n_via})")
        d0, _, _ = via_point_operators(n_via, self.horizon)
        n, _, d = self.q.shape
        flat = self.q.astype(np.float64).transpose(1, 0, 2).reshape(self.horizon, n * d)
        pts = np.linalg.lstsq(d0, flat, rcond=None)[0]  # (n_via + 2, N * d)
        ops = via_point_operators(n_via, horizon)
        q, qd, qdd = ((op @ pts).reshape(horizon, n, d).transpose(1, 0, 2).astype(np.float32) for op in ops)
        meta = dict(self.metadata, horizon=horizon, resampled_from=self.horizon)
        return ExpertSet(q=q, qd=qd, qdd=qdd, start=self.start.copy(), goal=self.goal.copy(),
                         context=self.context.copy(), metadata=meta)

    def with_reversed(self) -> "ExpertSet":
        """This set followed by its reversal (twice the trajectories, ARCHITECTURE.md §2)."""
        rev = self.reversed()
        meta = dict(self.metadata)
        meta["with_reversed"] = True
        return ExpertSet(q=np.concatenate([self.q, rev.q]), qd=np.concatenate([self.qd, rev.qd]),
                         qdd=np.concatenate([self.qdd, rev.qdd]), start=np.concatenate([self.start, rev.start]),
                         goal=np.concatenate([self.goal, rev.goal]), context=np.concatenate([self.context, rev.context]),
                         metadata=meta)



def summary(expert_set: ExpertSet) -> str:
    """Human-readable counts, solved and kept fractions, mean length and clearance."""
    m = expert_set.metadata
    counts = m.get("counts", {})
    n = len(expert_set)
    length = (np.linalg.norm(np.diff(expert_set.q.astype(np.float64), axis=1), axis=-1).sum(axis=1)
              if n else np.zeros(0))
    ctx = len(np.unique(expert_set.context)) if n else 0
    clear = m.get("clearance", {})
    timing = m.get("timing", {})
    lines = [
        f"expert set {m.get('robot', '?')}/{m.get('scene', '?')}: {n} trajectories, H={expert_set.horizon if n else m.get('horizon')}, "
        f"d={expert_set.dim if n else '?'}, n_via={m.get('n_via')}, seed={m.get('seed')}",
        f"  contexts: {m.get('contexts_solved', ctx)}/{m.get('contexts', '?')} solved "
        f"({100.0 * m.get('solved_fraction', 0.0):.1f}%), {counts.get('contexts_solved_by_rrt', 0)} via RRT seeds, "
        f"{counts.get('optima', '?')} distinct optima",
        f"  noisy copies: {counts.get('copies_kept', n)}/{counts.get('copies_tried', '?')} kept "
        f"({100.0 * m.get('kept_fraction', 0.0):.1f}%)",
        f"  length: mean {length.mean():.3f}, min {length.min():.3f}, max {length.max():.3f}" if n else "  length: -",
        f"  clearance: min over kept {_fmt(clear.get('min'))}, optima mean {_fmt(clear.get('optimum_mean'))}, "
        f"min {_fmt(clear.get('optimum_min'))}",
    ]
    if timing:
        lines.append(f"  time: {timing.get('seconds')} s on {timing.get('workers')} workers; per context "
                     f"{_fmt(timing.get('seconds_per_context'))} s wall in a worker, "
                     f"{_fmt(timing.get('cpu_seconds_per_context'))} s CPU")
        if timing.get("contexts_per_second_per_core") is not None:
            lines.append(f"  rate: {_fmt(timing['contexts_per_second_per_core'])} contexts/s per core "
                         f"(wall, {timing.get('pool', 'local')}), {_fmt(timing.get('contexts_per_cpu_second'))} "
                         f"contexts per CPU second")
    if m.get("code_version"):
        lines.append(f"  code {m['code_version']}, created {m.get('created')}")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.4f}"
