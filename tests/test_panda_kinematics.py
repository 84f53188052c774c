"""The Panda's torch kinematics held to Pinocchio, its gradients to finite differences, and its
collision spheres to the collision geometry they must cover (ARCHITECTURE.md §6)."""
from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
import torch
from scipy.spatial import ConvexHull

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


def _hull_triangles(geometry) -> np.ndarray:
    """(T, 3, 3) triangles of a solid's surface in its own frame: a convex hull's faces, a box's."""
    if isinstance(geometry, coal.Box):
        corners = geometry_vertices(geometry)                   # itertools.product order: x, y, z bits
        faces = []
        for axis in range(3):
            for side in (0, 1):
                quad = [k for k in range(8) if (k >> (2 - axis)) & 1 == side]
                a, b, c, d = corners[quad]                     # a square, in product order: a-b-d-c round it
                faces += [(a, b, d), (a, d, c)]
        return np.array(faces)
    # the hull of the vertices, which Coal's support function sees (the "convex" mesh keeps the
    # mesh's own triangles, and the meshes are not quite convex)
    v = geometry_vertices(geometry)
    return v[ConvexHull(v).simplices]


def test_the_spheres_hold_every_solid_surface_within_the_checkers_slack():
    """A certificate, not a sample: the distance outside the spheres' union is 1-Lipschitz, so over a
    triangle it is at most its value at the centroid plus the farthest corner's distance from it;
    triangles where that exceeds half the checker's SPHERE_SLACK (the slack's margin) are split in
    four until it does not (a triangle smaller than 0.1 mm that still exceeds it fails). The
    solids are what Coal checks (the hulls of the meshes' vertices, the fingers' boxes), and the
    spheres those of the joint that carries them, as PandaClearance measures them."""
    from flowmp.models.panda_collision import SPHERE_SLACK

    certified = SPHERE_SLACK / 2

    panda, kin = panda_model(), panda_kinematics()
    joint, local, radii = kin.sphere_joint.numpy(), kin.sphere_local.numpy(), kin.radii.numpy()
    worst_sampled = 0.0
    for obj in panda.solid_model.geometryObjects:
        if obj.parentJoint == 0:
            continue  # the base never moves: PandaClearance leaves it to Coal
        mine = joint == obj.parentJoint
        spheres = np.c_[local[mine], radii[mine]]
        tris = _hull_triangles(obj.geometry) @ obj.placement.rotation.T + obj.placement.translation
        while len(tris):
            centroid = tris.mean(axis=1)
            spread = np.linalg.norm(tris - centroid[:, None], axis=-1).max(axis=1)
            excess = _excess(centroid, spheres)
            worst_sampled = max(worst_sampled, float(excess.max()))
            open_ = excess + spread > certified
            stuck = open_ & (spread < 1e-4)
            assert not stuck.any(), f"{obj.name}: not certified, a point lies {excess[stuck].max():.4f} m outside"
            t = tris[open_]
            ab, bc, ca = (t[:, 0] + t[:, 1]) / 2, (t[:, 1] + t[:, 2]) / 2, (t[:, 2] + t[:, 0]) / 2
            tris = np.concatenate([np.stack(x, axis=1) for x in ((t[:, 0], ab, ca), (ab, t[:, 1], bc),
                                                                  (ca, bc, t[:, 2]), (ab, bc, ca))])
    assert worst_sampled > 0, "some of the surface lies outside the spheres: the slack is needed"


def test_poses_made_first_under_inference_mode_still_take_gradients_later():
    """The batched Rodrigues terms are cached: made first inside inference mode (as a network call
    might), they must not poison a later autograd graph."""
    from flowmp.models import panda_kinematics as pk

    pk._rodrigues_terms.cache_clear()
    with torch.inference_mode():
        pk.joint_poses(torch.zeros(2, 7, dtype=torch.float64))
    q = torch.zeros(3, 7, dtype=torch.float64, requires_grad=True)
    sphere_centers(q).sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_the_sphere_file_reader_rejects_what_it_cannot_read():
    assert read_sphere_file("a:\n- [0, 0, 0, 0.1]  # kept\n#- [1, 1, 1, 1]\nb:\n")["a"].shape == (1, 4)
    with pytest.raises(ValueError):
        read_sphere_file("a:\n- [0, 0, 0]\n")
    with pytest.raises(ValueError):
        read_sphere_file("a:\n- [0, 0, 0, -1]\n")
    with pytest.raises(ValueError):
        read_sphere_file("a:\n  radius: 3\n")
