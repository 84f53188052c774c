"""The bounds of one plan's work (ARCHITECTURE.md §7, "Bounded work"): what a request asks for
(`WorkCost`, checked against a caller's `WorkLimits` before anything runs) and when its work
must stop (`Deadline`, checked between steps by the sampler, the polish, the finish and the
fallback). No HTTP here: the service builds both from its settings and passes them in."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from .polish import PolishConfig
from .requests import Solver
from .sampler import EVALUATIONS_PER_STEP


class PlanInterrupted(Exception):
    """Raised by `Deadline.check` inside a stage: the deadline passed, or the caller cancelled
    the plan. The planner answers TIMED_OUT; nothing of the stage's work is kept."""

    def __init__(self, cancelled: bool):
        super().__init__("the plan was cancelled" if cancelled else "the plan's deadline passed")
        self.cancelled = cancelled


@dataclass(frozen=True, eq=False)
class Deadline:
    """When a plan's work must stop: `at` on the time.perf_counter() clock (None: no time
    limit), and `cancel`, an event the caller sets to stop the plan at once (a client that went
    away, a shutdown). Cheap to check: the loops call `check()` once per step."""

    at: float | None = None
    cancel: threading.Event | None = None

    @staticmethod
    def after(seconds: float | None, cancel: threading.Event | None = None) -> "Deadline":
        return Deadline(None if seconds is None else time.perf_counter() + seconds, cancel)

    @property
    def cancelled(self) -> bool:
        return self.cancel is not None and self.cancel.is_set()

    def expired(self) -> bool:
        return self.cancelled or (self.at is not None and time.perf_counter() > self.at)

    def remaining(self) -> float | None:
        """Seconds left (0 once cancelled or past; None without a time limit)."""
        if self.cancelled:
            return 0.0
        return None if self.at is None else max(0.0, self.at - time.perf_counter())

    def check(self) -> None:
        if self.expired():
            raise PlanInterrupted(self.cancelled)


NO_DEADLINE = Deadline()


class CostBoundError(ValueError):
    """A request whose work exceeds one of the caller's bounds: `bound` names it ("sampling",
    "polish", "obstacles"), `field` the request field to lower, `reason` the arithmetic."""

    def __init__(self, bound: str, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.bound = bound
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class WorkLimits:
    """A caller's maximum per request (the service's settings): sampling in trajectories x
    network evaluations x horizon, polish in iterations x trajectories x dense points,
    obstacles as the scene's and the request's together."""

    sampling: int
    polish: int
    obstacles: int


@dataclass(frozen=True)
class WorkCost:
    """What one resolved request asks of the planner, in the units of WorkLimits, and the
    factors behind each product (for the error message)."""

    trajectories: int
    evaluations: int
    horizon: int
    polish_iterations: int
    dense_points: int
    obstacles: int

    @property
    def sampling(self) -> int:
        return self.trajectories * self.evaluations * self.horizon

    @property
    def polish(self) -> int:
        return self.polish_iterations * self.trajectories * self.dense_points

    def check(self, limits: WorkLimits, names: dict[str, str] | None = None) -> None:
        """Raise CostBoundError for the first bound exceeded; `names` says what each bound is
        called where the caller sets it (e.g. an environment variable)."""
        names = names or {}
        where = lambda bound: f" ({names[bound]})" if bound in names else ""
        if self.sampling > limits.sampling:
            raise CostBoundError("sampling", "num_trajectories", (
                f"sampling cost num_trajectories x network evaluations x horizon = {self.trajectories} x "
                f"{self.evaluations} x {self.horizon} = {self.sampling} exceeds this server's maximum "
                f"{limits.sampling}{where('sampling')}: ask for fewer trajectories or steps"))
        if self.polish > limits.polish:
            raise CostBoundError("polish", "polish_iterations", (
                f"polish cost polish_iterations x num_trajectories x dense points = {self.polish_iterations} x "
                f"{self.trajectories} x {self.dense_points} = {self.polish} exceeds this server's maximum "
                f"{limits.polish}{where('polish')}: ask for fewer polish iterations or trajectories"))
        if self.obstacles > limits.obstacles:
            raise CostBoundError("obstacles", "obstacles", (
                f"{self.obstacles} obstacles (the scene's and the request's) exceed this server's maximum "
                f"{limits.obstacles}{where('obstacles')}"))


def work_cost(num_trajectories: int, steps: int, solver: Solver, horizon: int, polish_iterations: int,
              obstacles: int, dense_points: int = PolishConfig.dense) -> WorkCost:
    """The cost of a request with these resolved settings (models.resolve.ResolvedRequest)."""
    return WorkCost(num_trajectories, steps * EVALUATIONS_PER_STEP[solver], horizon, polish_iterations,
                    dense_points, obstacles)
