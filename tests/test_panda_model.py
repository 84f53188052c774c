"""The Panda's Pinocchio model and its registration as a robot (ARCHITECTURE.md §6): the arm's
seven joints with the URDF's limits, the open fingers in the collision model, and the
self-collision pairs the SRDF leaves."""
from __future__ import annotations

import itertools
import xml.etree.ElementTree as ET

import coal
import numpy as np
import pinocchio as pin
import pytest

from flowmp.models.panda import ARM_JOINTS, FINGER_OPENING, READY, geometry_vertices, panda_model
from flowmp.models.robots import get_robot, robot_names


def test_the_model_is_built_once_with_the_seven_arm_joints():
    panda = panda_model()
    assert panda_model() is panda
    assert panda.dof == panda.model.nq == panda.model.nv == 7
    assert tuple(panda.model.names[1:]) == ARM_JOINTS


def test_position_limits_are_the_urdf_ones():
    panda = panda_model()
    urdf = ET.parse(panda.urdf_path).getroot()
    limits = {j.get("name"): j.find("limit") for j in urdf.iter("joint")}
    lower = [float(limits[name].get("lower")) for name in ARM_JOINTS]
    upper = [float(limits[name].get("upper")) for name in ARM_JOINTS]
    np.testing.assert_array_equal(panda.lower, lower)
    np.testing.assert_array_equal(panda.upper, upper)
    assert not panda.lower.flags.writeable and not panda.upper.flags.writeable


def test_the_fingers_are_open_and_in_the_collision_model():
    panda = panda_model()
    model, data = panda.model, panda.model.createData()
    pin.forwardKinematics(model, data, np.array(READY))
    pin.updateFramePlacements(model, data)
    hand = data.oMf[model.getFrameId("panda_hand")]
    left = hand.actInv(data.oMf[model.getFrameId("panda_leftfinger")])
    right = hand.actInv(data.oMf[model.getFrameId("panda_rightfinger")])
    assert abs(left.translation[1] - FINGER_OPENING) < 1e-12 and abs(right.translation[1] + FINGER_OPENING) < 1e-12
    on_joint_7 = {model.frames[o.parentFrame].name for o in panda.collision_model.geometryObjects if o.parentJoint == 7}
    assert {"panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger"} <= on_joint_7
    assert set(panda.link_names) == {f"panda_link{i}" for i in range(8)} | {"panda_hand", "panda_leftfinger",
                                                                              "panda_rightfinger"}


def test_self_collision_pairs_are_all_pairs_minus_the_srdf_ones():
    panda = panda_model()
    objects = panda.collision_model.geometryObjects
    link = [panda.model.frames[o.parentFrame].name for o in objects]
    srdf = ET.parse(panda.srdf_path).getroot()
    disabled = {frozenset((d.get("link1"), d.get("link2"))) for d in srdf.iter("disable_collisions")}
    expected = {frozenset((objects[a].name, objects[b].name))
                for a, b in itertools.combinations(range(len(objects)), 2)
                if objects[a].parentJoint != objects[b].parentJoint          # rigidly joined: never a pair
                and frozenset((link[a], link[b])) not in disabled}
    actual = {frozenset(panda.pair_names(k)) for k in range(len(panda.collision_model.collisionPairs))}
    assert actual == expected
    assert frozenset(("panda_link0_0", "panda_hand_0")) in actual       # the hand can hit the base
    assert not any({name.split("_")[1] for name in pair} == {"leftfinger", "rightfinger"} for pair in actual)


def test_ready_and_mid_range_configurations_are_free_of_self_collision():
    panda = panda_model()
    assert panda.self_collisions(READY) == []
    assert panda.self_collisions(0.5 * (panda.lower + panda.upper)) == []
    # Pinocchio's neutral (all zeros) is no posture of the arm: joint 4 must stay below -0.0698,
    # and there the fingers lie on link 5.
    assert not get_robot("panda").within_limits(np.zeros(7))


def test_panda_is_a_registered_robot_beside_the_point_robots():
    assert {"panda", "point_mass_2d", "point_mass_3d"} <= set(robot_names())
    robot, panda = get_robot("panda"), panda_model()
    assert get_robot("panda") is robot
    assert robot.dof == 7 and not robot.is_point
    np.testing.assert_array_equal(robot.lower, panda.lower)
    np.testing.assert_array_equal(robot.upper, panda.upper)
    np.testing.assert_array_equal(robot.max_velocity, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_array_equal(robot.max_acceleration, [15, 7.5, 10, 12.5, 15, 20, 20])
    np.testing.assert_array_equal(robot.max_jerk, [7500, 3750, 5000, 6250, 7500, 10000, 10000])
    assert robot.check_step == 0.01
    assert robot.within_limits(READY) and not robot.within_limits(panda.upper + 0.01)
    for name in ("point_mass_2d", "point_mass_3d"):
        point = get_robot(name)
        assert point.is_point and point.collision_radius == 0.01 and point.check_step == 0.005
        assert point.within_limits(np.zeros(point.dof))


def test_the_solid_model_is_each_mesh_as_its_own_convex_hull():
    panda = panda_model()
    meshes, solids = panda.collision_model.geometryObjects, panda.solid_model.geometryObjects
    assert [o.name for o in meshes] == [o.name for o in solids]
    assert len(panda.solid_model.collisionPairs) == len(panda.collision_model.collisionPairs)
    for mesh, solid in zip(meshes, solids):
        if isinstance(mesh.geometry, coal.Box):
            assert isinstance(solid.geometry, coal.Box)
            continue
        assert isinstance(solid.geometry, coal.ConvexBase)
        v, hull = geometry_vertices(mesh.geometry), geometry_vertices(solid.geometry)
        # the hull keeps every vertex: none of the mesh lies inside it, so the mesh is convex
        assert len(hull) == len(v)
        assert np.abs(np.sort(hull, axis=0) - np.sort(v, axis=0)).max() < 1e-12
        tri = np.array([[mesh.geometry.tri_indices(i)[k] for k in range(3)] for i in range(mesh.geometry.num_tris)])
        volume = abs(np.einsum("ij,ij->i", v[tri[:, 0]], np.cross(v[tri[:, 1]], v[tri[:, 2]])).sum()) / 6
        assert volume == pytest.approx(solid.geometry.computeVolume(), rel=1e-3), mesh.name
