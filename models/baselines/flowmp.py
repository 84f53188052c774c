"""FlowMP itself behind the benchmark's sampler interface: the guided (or, with collision
weight 0, unguided) posterior field of a flow-matching checkpoint, any path and solver."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..field.checkpoint import LoadedModel
from ..requests import Channels, Guidance, GuidanceWeights, Solver
from ..resolve import guidance_weights
from ..sampler import EVALUATIONS_PER_STEP, sample_flow
from ..scenes import ObstacleTensors
from .interface import BaselineQuery, TrajectorySampler, UnsupportedQuery, rest_to_rest


def recommended_weights(model: LoadedModel, collision: float | None = None, solver: Solver | None = None,
                        steps: int | None = None) -> GuidanceWeights:
    """The card's calibrated guidance, optionally with another collision weight (0: prior only),
    for its own solver and steps or the given ones (models.resolve.guidance_weights)."""
    return guidance_weights(model.card.recommended, Guidance(collision=collision), solver, steps)


@dataclass(frozen=True)
class FlowMPSampler(TrajectorySampler):
    """solver, steps and weights left None are the card's recommendation."""

    model: LoadedModel
    solver: Solver | None = None
    steps: int | None = None
    weights: GuidanceWeights | None = None
    label: str = ""

    def __post_init__(self):
        rec = self.model.card.recommended
        for name, default in (("solver", rec.solver), ("steps", rec.steps)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, default)
        if self.weights is None:
            object.__setattr__(self, "weights", recommended_weights(self.model, None, self.solver, self.steps))

    @staticmethod
    def recommended(model: LoadedModel, guided: bool = True, label: str = "") -> "FlowMPSampler":
        return FlowMPSampler(model, weights=recommended_weights(model, None if guided else 0.0), label=label)

    @property
    def name(self) -> str:
        return self.label or f"flowmp_{self.model.path}_{self.solver.value}{self.steps}"

    @property
    def evaluations(self) -> int:
        return EVALUATIONS_PER_STEP[self.solver] * self.steps

    def sample(self, query: BaselineQuery) -> Channels:
        model, robot = self.model, query.robot
        if robot.name != model.robot:
            raise UnsupportedQuery(f"model {model.id!r} is for {model.robot!r}, not {robot.name!r}")
        if query.horizon != model.horizon:
            raise UnsupportedQuery(f"model {model.id!r} has horizon {model.horizon}, query asks {query.horizon}")
        flow = sample_flow(model, query.start, query.goal, query.batch,
                           ObstacleTensors.from_obstacles(query.obstacles, robot.dof, model.device),
                           robot.collision_radius, self.weights, self.steps, self.solver,
                           torch.Generator().manual_seed(query.seed))
        return rest_to_rest(flow.channels, query.start, query.goal)
