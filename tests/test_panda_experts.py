"""The Panda's expert data (ARCHITECTURE.md §2): the covering-sphere cost, tiny joint-space
datasets re-checked with a fresh exact Coal checker, the seeds, RRT-Connect in joint space (in
forked children only, never in this process) and the Ray pool. Tiny settings throughout."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from flowmp.models.baselines.ompl_forked import plan_rrt_isolated
from flowmp.models.experts import ExpertSet, default_config, generate_dataset, solve_context, summary
from flowmp.models.experts.cost import CappedField, ViaPointProblem, hinge_level
from flowmp.models.experts.panda import PandaExactCheck, PandaSphereField, panda_context
from flowmp.models.experts.solver import _spline
from flowmp.models.panda import READY
from flowmp.models.panda_collision import PandaCollisionChecker, world_objects
from flowmp.models.panda_kinematics import link_poses, panda_kinematics, sphere_centers
from flowmp.models.panda_scenes import above_floor, sample_panda_scene
from flowmp.models.robots import get_robot
from flowmp.models.scenes import Sphere, obstacle_from_dict
from flowmp.models.verify import positions_within_limits

PANDA = get_robot("panda")
# few restarts and generations: a test checks what is kept, not how good it is
TINY = default_config("panda-random", "panda", restarts=2, max_generations=15, candidates=8, rrt_seeds=1,
                      rrt_time=1.0)
SEED = 3


@pytest.fixture(scope="module")
def tiny_set() -> ExpertSet:
    return generate_dataset(PANDA, "panda-random", contexts=2, per_context=2, seed=SEED, workers=1, progress=False,
                            config=TINY)


def _instance(es: ExpertSet, context: int):
    source = es.metadata["context_scenes"][str(context)]
    return sample_panda_scene(source["family"], source["scene_seed"])


def test_the_cost_prefers_going_around_an_obstacle():
    """Joint 1 turns from -1 to 1 rad in the ready posture; a sphere sits where the hand passes at
    joint 1 = 0. The straight joint-space line goes through it, a detour lifting the shoulder
    (joint 2) does not: with the sphere the detour costs less, without it the line does."""
    start, goal = np.array(READY), np.array(READY)
    start[0], goal[0] = -1.0, 1.0
    kin = panda_kinematics()
    _, translations = link_poses(torch.tensor(np.array(READY)[None]), kin)
    obstacle = Sphere(tuple(translations[0, kin.link_names.index("panda_hand")].tolist()), 0.06)
    s = np.arange(1, TINY.n_via + 1) / (TINY.n_via + 1)
    line = start + s[:, None] * (goal - start)
    detour = line.copy()
    detour[:, 1] -= 0.8 * np.sin(np.pi * s)
    costs = {}
    for name, obstacles in (("obstacle", [obstacle]), ("empty", [])):
        field = PandaSphereField(obstacles, cap=hinge_level(PANDA, TINY))
        problem = ViaPointProblem(PANDA, obstacles, start, goal, TINY, field=field)
        costs[name] = problem.cost(np.stack([line, detour]).reshape(2, -1))
    assert costs["obstacle"][1] < costs["obstacle"][0]
    assert costs["empty"][0] < costs["empty"][1]
    # and Coal agrees which one collides
    (curves,) = _spline(start, goal, np.stack([line, detour]), 253)
    report = PandaExactCheck([obstacle]).check(curves)
    assert report.collision_free.tolist() == [False, True]
    assert report.min_clearance[0] < 0 < report.min_clearance[1]


def test_the_sphere_field_is_the_spheres_distance_and_floor():
    """The culled field equals the brute-force minimum over the arm's spheres (link 0 left out) of
    obstacle distance and height, less the radius, capped."""
    inst = sample_panda_scene("shelf", 0)
    q = torch.tensor(np.random.default_rng(0).uniform(PANDA.lower, PANDA.upper, size=(300, 7)), dtype=torch.float32)
    kin = panda_kinematics()
    arm = kin.sphere_joint > 0
    centres = sphere_centers(q.double(), kin)[:, arm].float()
    radii = kin.radii[arm].float()
    brute = CappedField(inst.obstacles, 3)
    world = (brute._sdf(centres.reshape(-1, 3), brute.packed).reshape(len(q), -1) - radii).amin(dim=1)
    floor = (centres[..., 2] - radii).amin(dim=1)
    for cap in (0.05, float("inf")):
        got_world, got_floor = PandaSphereField(inst.obstacles, cap=cap).parts(q)
        assert torch.allclose(got_world, world.clamp(max=cap), atol=1e-5)
        assert torch.allclose(got_floor, floor, atol=1e-5)
    field = PandaSphereField(inst.obstacles, cap=0.05)
    assert torch.allclose(field(q), torch.minimum(world, floor).clamp(max=0.05), atol=1e-5)


def test_a_tiny_panda_dataset_is_exact(tiny_set):
    es = tiny_set
    n = len(es)
    assert n > 0 and es.q.shape == es.qd.shape == es.qdd.shape == (n, 64, 7) and es.dim == 7
    assert es.q.dtype == np.float32 and es.start.shape == es.goal.shape == (n, 7)
    np.testing.assert_array_equal(es.q[:, 0], es.start)
    np.testing.assert_array_equal(es.q[:, -1], es.goal)
    assert np.all(es.qd[:, [0, -1]] == 0) and np.all(es.qdd[:, [0, -1]] == 0)
    m = es.metadata
    assert m["robot"] == "panda" and m["scene"] == "panda-random" and m["n_via"] == TINY.n_via
    assert [m["context_scenes"][k]["family"] for k in ("0", "1")] == ["table_top", "shelf"]
    assert m["counts"]["trajectories"] == n and m["timing"]["contexts_per_second_per_core"] > 0
    assert "contexts/s per core" in summary(es)
    for c in np.unique(es.context):
        inst = _instance(es, int(c))
        rows = es.context == c
        # the context's start and goal are its scene's picking query
        np.testing.assert_array_equal(es.start[rows], np.broadcast_to(inst.query.start.astype(np.float32), (rows.sum(), 7)))
        np.testing.assert_array_equal(es.goal[rows], np.broadcast_to(inst.query.goal.astype(np.float32), (rows.sum(), 7)))
        assert [obstacle_from_dict(o, 3) for o in m["context_obstacles"][str(c)]] == list(inst.obstacles)
        # a fresh exact checker: Coal at 1 cm sub-steps between the stored waypoints, self and world
        q = es.q[rows].astype(np.float64)
        checker = PandaCollisionChecker(world_objects(inst.obstacles), check_step=0.01)
        assert checker.check(q).collision_free.all()
        assert positions_within_limits(PANDA, q).all()
        assert above_floor(q.reshape(-1, 7)).all()


def test_panda_generation_is_deterministic_and_independent_of_workers(tiny_set):
    pooled = generate_dataset(PANDA, "panda-random", contexts=2, per_context=2, seed=SEED, workers=2,
                              progress=False, config=TINY)
    for name in ("q", "qd", "qdd", "start", "goal", "context"):
        np.testing.assert_array_equal(getattr(pooled, name), getattr(tiny_set, name))
    assert pooled.metadata["context_obstacles"] == tiny_set.metadata["context_obstacles"]


def test_a_panda_scene_must_be_a_family():
    with pytest.raises(ValueError, match="Panda scenes"):
        generate_dataset(PANDA, "simple2d", contexts=1, per_context=1, seed=0, workers=1, progress=False)
    with pytest.raises(ValueError, match="obstacles=None"):
        solve_context(PANDA, (), 0, 0, 1, 16, TINY, "shelf")


def test_joint_space_rrt_is_seeded_and_exact():
    """RRT-Connect in the 7-D joint space (the planner's Coal validity, models.worlds), in forked
    children (never in this process): the same seed gives the same path, and its polyline passes
    Coal at 1 cm sub-steps (the floor is not its business: the cost and the exact check see to it)."""
    from flowmp.models.baselines import ompl_rrt

    inst = sample_panda_scene("cage", 1)
    started = ompl_rrt.rng_started()
    paths = [plan_rrt_isolated(PANDA, inst.obstacles, inst.query.start, inst.query.goal, 2.0, 11, 0.001)
             for _ in range(2)]
    assert paths[0] is not None and paths[0].shape[1] == 7
    np.testing.assert_array_equal(paths[0], paths[1])
    np.testing.assert_array_equal(paths[0][0], inst.query.start)
    np.testing.assert_array_equal(paths[0][-1], inst.query.goal)
    assert PandaCollisionChecker(world_objects(inst.obstacles), check_step=0.01).check(paths[0][None]).collision_free[0]
    assert ompl_rrt.rng_started() == started


def test_a_context_no_restart_solves_gets_rrt_seeds():
    """One restart of two generations leaves this cage context unsolved; its RRT-Connect seeds solve it."""
    cfg = default_config("cage", "panda", restarts=1, max_generations=2)
    result = solve_context(PANDA, None, 6, 0, 2, 64, cfg, "cage")
    assert result.solved_by == "rrt" and result.optima >= 1 and result.copies_kept >= 1
    context = panda_context("cage", 6, np.random.SeedSequence([0, 6]).spawn(5)[0])
    assert (result.family, result.scene_seed) == (context.family, context.scene_seed)
    checker = PandaCollisionChecker(world_objects(context.instance.obstacles), check_step=0.01)
    assert checker.check(result.q.astype(np.float64)).collision_free.all()


def test_ray_tasks_give_the_same_dataset(tiny_set):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'flowmp[ray]'); not installed")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        via_ray = generate_dataset(PANDA, "panda-random", contexts=2, per_context=2, seed=SEED, progress=False,
                                   config=TINY, ray="auto")
    finally:
        ray.shutdown()
    for name in ("q", "qd", "qdd", "start", "goal", "context"):
        np.testing.assert_array_equal(getattr(via_ray, name), getattr(tiny_set, name))
    assert via_ray.metadata["timing"]["pool"] == "ray" and via_ray.metadata["timing"]["workers"] == 1
