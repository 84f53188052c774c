"""The Panda's torch kinematics held to Pinocchio, its gradients to finite differences, and its
collision spheres to the collision geometry they must cover (ARCHITECTURE.md §6)."""
from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
import torch

from flowmp.models.panda import geometry_vertices, link_vertices, panda_model
from flowmp.models.panda_kinematics import (link_poses, panda_kinematics, read_sphere_file, sphere_centers,
                                            sphere_radii)

VERTEX_TOLERANCE = 1e-3    # m: every vertex inside the union of its link's spheres
SURFACE_TOLERANCE = 3e-3   # m: points sampled on the meshes' triangles and the boxes' faces


def random_configurations(n: int, seed: int) -> np.ndarray:
    panda = panda_model()
    return np.random.default_rng(seed).uniform(panda.lower, panda.upper, size=(n, panda.dof))


def test_link_poses_match_pinocchio_on_1000_configurations():
    panda, kin = panda_model(), panda_kinematics()
    q = random_configurations(1000, seed=0)
    rotations, translations = link_poses(torch.from_numpy(q))
    assert rotations.dtype == torch.float64 and rotations.shape == (1000, len(kin.link_names), 3, 3)
    assert translations.shape == (1000, len(kin.link_names), 3)
    model, data = panda.model, panda.model.createData()
    frame_ids = [model.getFrameId(name) for name in kin.link_names]
    expected_r = np.empty(rotations.shape)
    expected_t = np.empty(translations.shape)
    for b, qb in enumerate(q):
        pin.forwardKinematics(model, data, qb)
        pin.updateFramePlacements(model, data)
        for k, f in enumerate(frame_ids):
            expected_r[b, k] = data.oMf[f].rotation
            expected_t[b, k] = data.oMf[f].translation
    assert np.abs(translations.numpy() - expected_t).max() < 1e-6
    assert np.abs(rotations.numpy() - expected_r).max() < 1e-6
    assert {"panda_link0", "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger"} <= set(kin.link_names)


def test_float32_keeps_its_dtype_and_agrees_with_float64():
    q = torch.from_numpy(random_configurations(64, seed=1))
    r64, t64 = link_poses(q)
    r32, t32 = link_poses(q.float())
    assert r32.dtype == t32.dtype == torch.float32
    assert (t32.double() - t64).abs().max() < 1e-5 and (r32.double() - r64).abs().max() < 1e-5
    assert sphere_centers(q.float()).dtype == torch.float32
    assert sphere_radii().dtype == torch.float32 and sphere_radii(torch.float64).dtype == torch.float64


def test_base_is_at_the_origin_and_shapes_follow_the_spheres():
    kin = panda_kinematics()
    q = torch.from_numpy(random_configurations(5, seed=2))
    rotations, translations = link_poses(q)
    base = kin.link_names.index("panda_link0")
    assert torch.allclose(translations[:, base], torch.zeros(5, 3, dtype=torch.float64))
    assert torch.allclose(rotations[:, base], torch.eye(3, dtype=torch.float64).expand(5, 3, 3))
    centers = sphere_centers(q)
    assert centers.shape == (5, len(kin.radii), 3) and sphere_radii().shape == (len(kin.radii),)


def test_sphere_gradients_match_central_differences():
    rng = np.random.default_rng(3)
    q = torch.from_numpy(random_configurations(4, seed=3)).requires_grad_(True)
    weights = torch.from_numpy(rng.normal(size=(len(panda_kinematics().radii), 3)))

    def scalar(x):
        c = sphere_centers(x)
        return (c * weights).sum() + (c ** 2).sum()

    (grad,) = torch.autograd.grad(scalar(q), q)
    eps = 1e-6
    numeric = torch.zeros_like(q)
    with torch.no_grad():
        for b in range(q.shape[0]):
            for i in range(q.shape[1]):
                step = torch.zeros_like(q)
                step[b, i] = eps
                numeric[b, i] = (scalar(q + step) - scalar(q - step)) / (2 * eps)
    assert torch.allclose(grad, numeric, rtol=1e-6, atol=1e-7), (grad - numeric).abs().max()


def _spheres_by_link() -> dict[str, np.ndarray]:
    kin = panda_kinematics()
    model = panda_model().model
    out: dict[str, list] = {}
    # the spheres are stored in joint frames; bring them back to their link frames
    for link, joint_local, r in zip(kin.sphere_link, kin.sphere_local.numpy(), kin.radii.numpy()):
        frame = model.frames[model.getFrameId(link)]
        local = frame.placement.rotation.T @ (joint_local - frame.placement.translation)
        out.setdefault(link, []).append(np.r_[local, r])
    return {k: np.array(v) for k, v in out.items()}


def _excess(points: np.ndarray, spheres: np.ndarray) -> np.ndarray:
    """How far each point lies outside the union of the spheres (<= 0: inside)."""
    return (np.linalg.norm(points[:, None] - spheres[None, :, :3], axis=-1) - spheres[None, :, 3]).min(axis=1)


def _surface_points(obj, rng: np.random.Generator, n: int) -> np.ndarray:
    """n points on a collision geometry's surface, in its own frame."""
    g = obj.geometry
    if isinstance(g, coal.Box):
        half = np.asarray(g.halfSide)
        p = rng.uniform(-1, 1, size=(n, 3)) * half
        axis = rng.integers(0, 3, size=n)
        p[np.arange(n), axis] = rng.choice([-1.0, 1.0], size=n) * half[axis]
        return p
    v = geometry_vertices(g)
    tri = np.array([[g.tri_indices(i)[k] for k in range(3)] for i in range(g.num_tris)])
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    return a[pick] + u[:, None] * (b[pick] - a[pick]) + w[:, None] * (c[pick] - a[pick])


def test_spheres_cover_every_vertex_of_every_link():
    panda, spheres = panda_model(), _spheres_by_link()
    vertices = link_vertices(panda)
    assert set(vertices) == set(panda.link_names) == set(spheres), "every link with geometry has spheres"
    assert {"panda_hand", "panda_leftfinger", "panda_rightfinger"} <= set(vertices)
    worst = {link: float(_excess(v, spheres[link]).max()) for link, v in vertices.items()}
    assert all(e <= VERTEX_TOLERANCE for e in worst.values()), worst


def test_spheres_cover_the_surfaces_between_the_vertices():
    panda, spheres = panda_model(), _spheres_by_link()
    rng = np.random.default_rng(4)
    worst: dict[str, float] = {}
    for obj in panda.collision_model.geometryObjects:
        frame = panda.model.frames[obj.parentFrame]
        to_link = frame.placement.inverse() * obj.placement
        p = _surface_points(obj, rng, 3000) @ to_link.rotation.T + to_link.translation
        worst[obj.name] = max(worst.get(obj.name, -np.inf), float(_excess(p, spheres[frame.name]).max()))
    assert all(e <= SURFACE_TOLERANCE for e in worst.values()), worst


def test_the_sphere_file_reader_rejects_what_it_cannot_read():
    assert read_sphere_file("a:\n- [0, 0, 0, 0.1]  # kept\n#- [1, 1, 1, 1]\nb:\n")["a"].shape == (1, 4)
    with pytest.raises(ValueError):
        read_sphere_file("a:\n- [0, 0, 0]\n")
    with pytest.raises(ValueError):
        read_sphere_file("a:\n- [0, 0, 0, -1]\n")
    with pytest.raises(ValueError):
        read_sphere_file("a:\n  radius: 3\n")
