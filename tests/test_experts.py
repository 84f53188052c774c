"""Expert data (ARCHITECTURE.md §2) and the OMPL RRT-Connect baseline: real CMA-ES, OMPL and Coal at
tiny sizes."""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from flowmp.models.baselines.ompl_rrt import StateChecker, path_length, resample_path
from flowmp.models.collision import CollisionChecker
from flowmp.models.experts import ContextResult, ExpertSet, default_config, generate_dataset, solve_context, summary
from flowmp.models.experts.cost import CappedField
from flowmp.models.baselines.ompl_forked import array_from_bytes, array_to_bytes, plan_rrt_isolated
from flowmp.models.robots import get_robot
from flowmp.models.scenes import load_scene, random_scene, signed_distance
from flowmp.models.verify import positions_within_limits

ROBOT_2D = get_robot("point_mass_2d")


@pytest.fixture(scope="module")
def simple_set() -> ExpertSet:
    return generate_dataset(ROBOT_2D, "simple2d", contexts=3, per_context=4, seed=7, workers=1, progress=False)


def test_generate_shapes_endpoints_and_rest(simple_set):
    es = simple_set
    n = len(es)
    assert n > 0
    assert es.q.shape == es.qd.shape == es.qdd.shape == (n, 64, 2)
    assert es.q.dtype == np.float32 and es.start.shape == es.goal.shape == (n, 2) and es.context.shape == (n,)
    np.testing.assert_array_equal(es.q[:, 0], es.start)
    np.testing.assert_array_equal(es.q[:, -1], es.goal)
    assert np.all(es.qd[:, [0, -1]] == 0) and np.all(es.qdd[:, [0, -1]] == 0)
    # the rest-to-rest spline is at rest near the ends as well (not just the forced samples)
    assert np.abs(es.qd[:, 1]).max() < 0.2 * np.abs(es.qd).max()
    assert np.all(np.linalg.norm(es.goal - es.start, axis=1) >= 1.0)
    m = es.metadata
    assert m["robot"] == "point_mass_2d" and m["scene"] == "simple2d" and m["horizon"] == 64
    assert m["contexts"] == 3 and m["per_context"] == 4 and m["seed"] == 7 and m["n_via"] == 8
    assert m["counts"]["trajectories"] == n and 0 < m["kept_fraction"] <= 1
    assert set(es.context.tolist()) <= {0, 1, 2} and m["contexts_solved"] >= 2
    assert "code_version" in m and "created" in m
    text = summary(es)
    assert "trajectories" in text and "solved" in text and "kept" in text


def test_generated_trajectories_are_collision_free_by_coal(simple_set):
    es = simple_set
    checker = CollisionChecker(ROBOT_2D, load_scene("simple2d").obstacles)
    report = checker.check(es.q.astype(np.float64))
    assert report.collision_free.all()
    assert (report.min_clearance > 0).all()
    assert positions_within_limits(ROBOT_2D, es.q).all()


def test_same_seed_same_arrays(simple_set):
    again = generate_dataset(ROBOT_2D, "simple2d", contexts=3, per_context=4, seed=7, workers=1, progress=False)
    for name in ("q", "qd", "qdd", "start", "goal", "context"):
        np.testing.assert_array_equal(getattr(again, name), getattr(simple_set, name))


def test_result_does_not_depend_on_workers(simple_set):
    """Per-context seeds: 2 forked workers reproduce the in-process run."""
    pooled = generate_dataset(ROBOT_2D, "simple2d", contexts=3, per_context=4, seed=7, workers=2, progress=False)
    for name in ("q", "qd", "qdd", "context"):
        np.testing.assert_array_equal(getattr(pooled, name), getattr(simple_set, name))


def test_worker_errors_are_raised_with_their_traceback():
    """restarts=0 fails inside solve_context (nothing to stack): the parent raises it and
    leaves no worker behind."""
    import multiprocessing as mp

    with pytest.raises(RuntimeError, match="need at least one array"):
        generate_dataset(ROBOT_2D, "simple2d", contexts=3, per_context=2, seed=1, workers=2, progress=False,
                         config=default_config("simple2d", restarts=0))
    assert not mp.active_children()


def test_context_result_bytes_are_pickle_free_and_exact():
    """What a worker sends back: np.savez bytes that load without pickle into an equal result."""
    import io

    scene = random_scene(2, np.random.default_rng(4))
    solved = solve_context(ROBOT_2D, None, 0, 3, 2, 16, default_config("random"))
    unsolved = ContextResult(5, np.full(2, np.nan, np.float32), np.full(2, np.nan, np.float32),
                             *(np.zeros((0, 16, 2), np.float32),) * 3, 0, None, 0, 0, float("inf"), (), 0.1, 0.2,
                             tuple(o.to_dict() for o in scene.obstacles))
    for result in (solved, unsolved):
        data = result.to_bytes()
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            assert {"q", "qd", "qdd", "start", "goal", "scalars"} == set(z.files)
        back = ContextResult.from_bytes(data)
        for name in ("start", "goal", "q", "qd", "qdd"):
            np.testing.assert_array_equal(getattr(back, name), getattr(result, name))
            assert getattr(back, name).dtype == getattr(result, name).dtype
        for name in ("index", "optima", "solved_by", "copies_tried", "copies_kept", "min_clearance",
                     "optimum_clearance", "seconds", "cpu_seconds", "obstacles"):
            assert getattr(back, name) == getattr(result, name), name
    assert solved.copies_kept > 0 and len(solved.obstacles) >= 4


def test_rrt_child_sends_npy_bytes_not_pickle():
    path = np.random.default_rng(0).normal(size=(7, 2))
    data = array_to_bytes(path)
    assert data.startswith(b"\x93NUMPY")
    back = array_from_bytes(data)
    assert back.dtype == np.float64 and np.array_equal(back, path)
    with pytest.raises(ValueError):
        array_to_bytes(np.array([None, 1], dtype=object))  # object arrays would need pickle


def test_isolated_rrt_is_reproducible_from_its_seed():
    """Each seeded call plans in a fresh forked child, so the same seed gives the same path
    however often this process asks, and this process never draws OMPL random numbers."""
    from flowmp.models.baselines import ompl_rrt

    scene = load_scene("maze2d")
    start, goal = np.array([-0.875, -0.875]), np.array([0.875, 0.875])
    started = ompl_rrt.rng_started()
    paths = [plan_rrt_isolated(ROBOT_2D, scene.obstacles, start, goal, 2.0, 12, 0.005) for _ in range(2)]
    assert paths[0] is not None and paths[0].dtype == np.float64 and paths[0].shape[1] == 2
    np.testing.assert_array_equal(paths[0], paths[1])
    other = plan_rrt_isolated(ROBOT_2D, scene.obstacles, start, goal, 2.0, 13, 0.005)
    assert other is not None and not (other.shape == paths[0].shape and np.array_equal(other, paths[0]))
    np.testing.assert_array_equal(paths[0][0], start)
    np.testing.assert_array_equal(paths[0][-1], goal)
    assert ompl_rrt.rng_started() == started
    inside_wall = np.array([-0.75, -0.875])
    assert plan_rrt_isolated(ROBOT_2D, scene.obstacles, inside_wall, goal, 0.2, 12, 0.005) is None


def test_the_experts_package_imports_no_pickle():
    import ast
    from pathlib import Path

    import flowmp.models.experts as experts

    for source in Path(experts.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(source.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in {"pickle", "cPickle", "dill", "cloudpickle"} for n in names), source


def _fd_mismatch(q: np.ndarray, qd: np.ndarray) -> float:
    """Largest |dQ/ds (central differences) - Q'| relative to the largest |Q'|."""
    fd = np.gradient(q.astype(np.float64), 1.0 / (q.shape[1] - 1), axis=1)
    return float(np.abs(fd[:, 1:-1] - qd[:, 1:-1]).max() / np.abs(qd).max())


def test_reversed_swaps_and_negates(simple_set):
    es = simple_set
    rev = es.reversed()
    np.testing.assert_array_equal(rev.q, es.q[:, ::-1])
    np.testing.assert_array_equal(rev.qd, -es.qd[:, ::-1])
    np.testing.assert_array_equal(rev.qdd, es.qdd[:, ::-1])
    np.testing.assert_array_equal(rev.start, es.goal)
    np.testing.assert_array_equal(rev.goal, es.start)
    np.testing.assert_array_equal(rev.q[:, 0], rev.start)
    # Q' is the phase derivative of Q in both directions, Q'' that of Q'
    assert _fd_mismatch(es.q, es.qd) < 0.02
    assert _fd_mismatch(rev.q, rev.qd) < 0.02
    assert _fd_mismatch(es.qd, es.qdd) < 0.1 and _fd_mismatch(rev.qd, rev.qdd) < 0.1
    back = rev.reversed()
    np.testing.assert_array_equal(back.q, es.q)
    np.testing.assert_array_equal(back.qd, es.qd)
    both = es.with_reversed()
    assert len(both) == 2 * len(es)


def test_save_load_roundtrip(simple_set, tmp_path):
    path = tmp_path / "experts.npz"
    simple_set.save(path)
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert {"q", "qd", "qdd", "start", "goal", "context", "metadata"} <= set(z.files)
    loaded = ExpertSet.load(path)
    for name in ("q", "qd", "qdd", "start", "goal", "context"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(simple_set, name))
    assert loaded.metadata == simple_set.metadata


def test_random_scene_contexts_keep_their_obstacles():
    es = generate_dataset(ROBOT_2D, "random", contexts=2, per_context=2, seed=3, workers=1, progress=False)
    fields = es.metadata["context_obstacles"]
    # a context's obstacles come back from a worker process unchanged
    pooled = generate_dataset(ROBOT_2D, "random", contexts=2, per_context=2, seed=3, workers=2, progress=False)
    assert pooled.metadata["context_obstacles"] == fields
    np.testing.assert_array_equal(pooled.q, es.q)
    assert set(fields) == {"0", "1"} and all(len(f) >= 4 for f in fields.values())
    # each context's field is reproducible from (seed, index) and its trajectories avoid it
    for c in np.unique(es.context):
        from flowmp.models.scenes import obstacle_from_dict

        obstacles = [obstacle_from_dict(o, 2) for o in fields[str(c)]]
        report = CollisionChecker(ROBOT_2D, obstacles).check(es.q[es.context == c].astype(np.float64))
        assert report.collision_free.all()


def test_capped_field_is_the_analytic_distance():
    rng = np.random.default_rng(0)
    for scene in (load_scene("maze2d"), load_scene("dense2d"), load_scene("spheres3d"), random_scene(3, rng)):
        robot = get_robot(f"point_mass_{scene.dim}d")
        field = CappedField(scene.obstacles, scene.dim, cap=0.06, lower=robot.lower, upper=robot.upper)
        p = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(4000, scene.dim)), dtype=torch.float32)
        ref = signed_distance(p, scene.tensors()).clamp(max=0.06)
        assert torch.allclose(field(p), ref, atol=1e-6)


def test_state_checker_matches_torch_signed_distance():
    scene = load_scene("narrow_passage2d")
    checker = StateChecker(ROBOT_2D, scene.obstacles, margin=0.0)
    p = np.random.default_rng(1).uniform(-1, 1, size=(2000, 2))
    ref = signed_distance(torch.as_tensor(p), scene.tensors(dtype=torch.float64)).numpy()
    np.testing.assert_allclose(checker.signed_distance(p), ref, atol=1e-12)
    valid = np.array([checker.valid_point(x) for x in p])
    np.testing.assert_array_equal(valid, ref > ROBOT_2D.collision_radius)
    assert isinstance(checker([0.0, 0.0]), bool)


def test_rrt_connect_solves_maze_between_far_cells():
    scene = load_scene("maze2d")
    start, goal = np.array([-0.875, -0.875]), np.array([0.875, 0.875])
    t0 = time.perf_counter()
    # in a forked child like every RRT-Connect of the suite: one in-process run would leave this
    # process's OMPL stream drawn, and forked runs after it could not honour their seeds
    path = plan_rrt_isolated(ROBOT_2D, scene.obstacles, start, goal, 5.0, 1)
    assert time.perf_counter() - t0 < 8.0
    assert path is not None and path.shape[1] == 2
    np.testing.assert_array_equal(path[0], start)
    np.testing.assert_array_equal(path[-1], goal)
    assert path_length(path) > np.linalg.norm(goal - start)  # the maze forces a detour
    report = CollisionChecker(ROBOT_2D, scene.obstacles).check(path[None])
    assert report.collision_free[0]


def test_rrt_rejects_invalid_start():
    scene = load_scene("maze2d")
    inside_wall = np.array([-0.75, -0.875])
    assert plan_rrt_isolated(ROBOT_2D, scene.obstacles, inside_wall, np.array([0.875, 0.875]), 0.2, 1) is None


def test_resample_path_by_arc_length():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    out = resample_path(path, 4)
    np.testing.assert_allclose(out, [[0, 0], [1, 0], [1, 1], [1, 2]], atol=1e-12)
    assert resample_path(path, 7).shape == (7, 2)
    np.testing.assert_allclose(resample_path(path, 3, fractions=np.array([0.5, 1.0, 0.0])),
                               [[1, 0.5], [1, 2], [0, 0]], atol=1e-12)


def test_resampling_a_dataset_to_another_horizon_is_exact():
    """Experts are interpolating quintics through their via-points: at_horizon recovers
    them and evaluates the same splines at the new length (checked against a direct build)."""
    from flowmp.models.experts import ExpertSet
    from flowmp.models.splines import via_point_operators

    rng = np.random.default_rng(3)
    n_via, n = 5, 6
    pts = rng.normal(size=(n, n_via + 2, 2))
    pts[:, 0], pts[:, -1] = pts[:, :1].mean(axis=1), pts[:, -1:].mean(axis=1)
    build = lambda length: [np.einsum("lk,nkd->nld", op, pts).astype(np.float32) for op in via_point_operators(n_via, length)]
    q, qd, qdd = build(64)
    data = ExpertSet(q, qd, qdd, q[:, 0].copy(), q[:, -1].copy(), np.arange(n), {"n_via": n_via, "horizon": 64})
    resampled = data.at_horizon(256)
    expected = build(256)
    assert resampled.horizon == 256 and resampled.metadata["resampled_from"] == 64
    for got, want in zip((resampled.q, resampled.qd, resampled.qdd), expected):
        assert np.allclose(got, want, atol=1e-4 * (1 + np.abs(want).max()))
