"""The rows of the paper tables: one TableRow per (scene, method), summarised from the
per-query measurements a RowAccumulator collects (bench/paper_tables.py runs them,
bench/tables_report.py writes and reads them)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flowmp.models.metrics import (homotopy_classes, integration_error, mean_squared_jerk, normalised_jerk, path_length,
                                  smoothness, waypoint_variance)
from flowmp.models.finish import Verified
from flowmp.models.requests import StageTimings

TABLE_PARTS = ("main", "lengths", "nfe")
BATCH = 25  # trajectories per query, as the service default


@dataclass
class TableRow:
    scene: str
    method: str
    length: int
    queries: int
    success: float
    fraction_valid: float
    time_mean_ms: float
    time_std_ms: float
    sampling_ms: float
    path_length: float
    smoothness: float
    mean_squared_jerk: float
    integration_error_raw: list[float] = field(default_factory=list)
    integration_error_final: list[float] = field(default_factory=list)
    waypoint_variance: float = float("nan")
    homotopy_classes: float = float("nan")
    evaluations: int = 0
    note: str = ""
    normalised_jerk: float = float("nan")  # median over queries of each query's median over its valid ones


@dataclass
class RowAccumulator:
    """Per-query measurements of one method, summarised into a TableRow."""

    success: list = field(default_factory=list)
    fraction: list = field(default_factory=list)
    total_ms: list = field(default_factory=list)
    sampling_ms: list = field(default_factory=list)
    length: list = field(default_factory=list)
    smooth: list = field(default_factory=list)
    jerk: list = field(default_factory=list)
    err_raw: list = field(default_factory=list)
    err_final: list = field(default_factory=list)
    variance: list = field(default_factory=list)
    classes: list = field(default_factory=list)
    normalised: list = field(default_factory=list)

    def add_verified(self, verified: Verified, timing: StageTimings, centres: np.ndarray):
        valid = [t for t in verified.trajectories if t.valid]
        self.success.append(bool(valid))
        self.fraction.append(len(valid) / len(verified.trajectories))
        self.total_ms.append(timing.total)
        self.sampling_ms.append(timing.sampling)
        chosen = valid or list(verified.trajectories)
        q = np.stack([t.q for t in chosen])
        qd = np.stack([t.qd for t in chosen])
        ts = np.stack([t.t for t in chosen])
        qdd = np.stack([t.qdd for t in chosen])
        if valid:  # quality of what a user gets: the valid trajectories
            self.length.append(path_length(q).mean())
            self.smooth.append(smoothness(qd).mean())
            self.jerk.append(mean_squared_jerk(ts, qdd).mean())
            if all(t.qddd is not None for t in valid):
                self.normalised.append(float(np.median(normalised_jerk(ts, q, np.stack([t.qddd for t in valid])))))
            self.variance.append(waypoint_variance(q))
            if q.shape[-1] == 2:  # winding numbers are planar
                self.classes.append(homotopy_classes(q, centres))
        self.err_final.append(integration_error(ts, q, qd).mean(axis=0))

    def row(self, scene: str, method: str, length: int, evaluations: int = 0, note: str = "") -> TableRow:
        mean = lambda v: float(np.mean(v)) if len(v) else float("nan")
        vec = lambda v: [float(x) for x in np.mean(v, axis=0)] if len(v) else []
        return TableRow(scene, method, length, len(self.success), mean(self.success), mean(self.fraction),
                        mean(self.total_ms), float(np.std(self.total_ms)) if self.total_ms else float("nan"),
                        mean(self.sampling_ms), mean(self.length), mean(self.smooth), mean(self.jerk),
                        vec(self.err_raw), vec(self.err_final), mean(self.variance), mean(self.classes), evaluations, note,
                        float(np.median(self.normalised)) if self.normalised else float("nan"))
