"""FlowMP itself behind the benchmark's sampler interface: the guided (or, with collision
weight 0, unguided) posterior field of a flow-matching checkpoint, any path and solver."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..field.checkpoint import LoadedModel
from ..planner import guidance_weights
from ..requests import Channels, Guidance, Solver
from ..sampler import EVALUATIONS_PER_STEP, GuidanceWeights, sample_flow
from ..scenes import ObstacleTensors
from .interface import BaselineQuery, TrajectorySampler, UnsupportedQuery, rest_to_rest


def recommended_weights(model: LoadedModel, collision: float | None = None) -> GuidanceWeights:
    """The card's calibrated guidance, optionally with another collision weight (0: prior only)."""
    return guidance_weights(model.recommended.get("guidance", {}), Guidance(collision=collision))


@dataclass(frozen=True)
class FlowMPSampler(TrajectorySampler):
    model: LoadedModel
    solver: Solver = Solver.RK4
    steps: int = 30
    weights: GuidanceWeights = field(default_factory=GuidanceWeights)
    label: str = ""

    @staticmethod
    def recommended(model: LoadedModel, guided: bool = True, label: str = "") -> "FlowMPSampler":
        rec = model.recommended
        return FlowMPSampler(model, Solver(rec.get("solver", "rk4")), int(rec.get("steps", 30)),
                             recommended_weights(model, None if guided else 0.0), label)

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
