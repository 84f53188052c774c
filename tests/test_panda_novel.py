"""The probe of scene kinds no Panda model was trained on (bench/panda_novel.py): seeded scenes,
free starts, goals that IK reaches collision-free."""
from __future__ import annotations

import numpy as np

from flowmp.bench.panda_novel import TOLERANCE, novel_queries
from flowmp.models.panda_collision import PandaCollisionChecker, world_objects
from flowmp.models.panda_ik import solve_ik


def test_novel_queries_are_seeded_with_free_starts_and_goals_ik_reaches_free():
    for scene in ("bin", "window"):
        first, again, other = (novel_queries(scene, 1, seed) for seed in (0, 0, 1))
        assert len(first) == 1 and len(other) == 1
        assert first[0].obstacles == again[0].obstacles and np.array_equal(first[0].start, again[0].start)
        assert first[0].obstacles != other[0].obstacles
        q = first[0]
        checker = PandaCollisionChecker(world_objects(q.obstacles))
        assert not checker.configurations_in_collision(q.start[None])[0]
        ik = solve_ik(q.position, q.orientation, rng=7, random_seeds=1024, checker=checker,
                      position_tolerance=TOLERANCE[0], orientation_tolerance=TOLERANCE[1])
        assert ik.found
