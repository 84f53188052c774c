"""When a plan's work must stop (ARCHITECTURE.md §7, "Bounded work"): `Deadline`, checked between
steps and chunks by every long stage, and `PlanInterrupted`, what its check raises. Apart from
models.budget so that the low-level stages (Coal, Ruckig, the clearance) can take one without
importing the request records."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass


class PlanInterrupted(Exception):
    """Raised by `Deadline.check` inside a stage: the deadline passed, or the caller cancelled
    the plan. Nothing of the interrupted step's work is kept; the planner answers with what
    earlier stages verified (a cancelled plan, or one with nothing valid: TIMED_OUT)."""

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
