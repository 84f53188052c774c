"""The probe of scene kinds no Panda model was trained on (bench/panda_novel.py): seeded scenes,
free starts, goals whose IK solution is free and within the tolerance."""
from __future__ import annotations

import numpy as np

from flowmp.bench.panda_novel import TOLERANCE, novel_queries
from flowmp.models.panda_collision import PandaCollisionChecker, world_objects
from flowmp.models.panda_ik import pose_errors


def test_novel_queries_are_seeded_with_free_starts_and_goals_a_free_ik_solution_reaches():
    (first,), (again,), (other,) = (novel_queries("bin", 1, seed, feasible_seeds=128) for seed in (0, 0, 1))
    assert first is not None and other is not None
    assert first.obstacles == again.obstacles and np.array_equal(first.start, again.start)
    assert first.obstacles != other.obstacles
    checker = PandaCollisionChecker(world_objects(first.obstacles))
    assert not checker.configurations_in_collision(np.stack([first.start, first.solution])).any()
    position_error, orientation_error = pose_errors(first.solution[None], first.position, first.orientation)
    assert position_error[0] <= TOLERANCE[0] and orientation_error[0] <= TOLERANCE[1]
