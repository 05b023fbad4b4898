"""The parameter table, the joint coupling and the generated URDF agree with the hand facts
(docs/method.md, "The hand")."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch
from lensdff.shared.hand import params
from lensdff.shared.hand.params import (
    HAND,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_UPPER_RAD,
    URDF_JOINT_NAMES,
    expand_joints,
    expand_joints_torch,
)
from lensdff.shared.hand.structure import LINKS
from lensdff.shared.hand.urdf import hand_urdf
from lensdff.shared.messages import NUM_HAND_JOINTS


def test_fifteen_dof_in_finger_major_order():
    assert len(JOINT_NAMES) == NUM_HAND_JOINTS == 15
    assert JOINT_NAMES[:6] == (
        "thumb_j0",
        "thumb_j1",
        "thumb_j2",
        "index_j0",
        "index_j1",
        "index_j2",
    )
    assert JOINT_NAMES[-1] == "little_j2"
    assert len(URDF_JOINT_NAMES) == 20
    assert URDF_JOINT_NAMES[:4] == ("thumb_j0", "thumb_j1", "thumb_j2", "thumb_j3")


def test_limits_are_the_public_ones_in_radians():
    per_finger_lower = np.deg2rad([-15.0, 0.0, 0.0])
    per_finger_upper = np.deg2rad([15.0, 85.0, 65.0])
    np.testing.assert_allclose(JOINT_LOWER_RAD, np.tile(per_finger_lower, 5))
    np.testing.assert_allclose(JOINT_UPPER_RAD, np.tile(per_finger_upper, 5))
    assert JOINT_LOWER_RAD.shape == JOINT_UPPER_RAD.shape == (15,)
    with pytest.raises(ValueError):
        JOINT_LOWER_RAD[0] = 0.0  # shared constants are read-only


def test_expansion_copies_j2_into_j3():
    joints = np.arange(15, dtype=float)
    expanded = expand_joints(joints)
    assert expanded.shape == (20,)
    for f in range(5):
        j0, j1, j2, j3 = expanded[4 * f : 4 * f + 4]
        assert (j0, j1, j2) == tuple(joints[3 * f : 3 * f + 3])
        assert j3 == j2
    np.testing.assert_array_equal(params.EXPANSION_20_15 @ joints, expanded)


def test_torch_expansion_is_differentiable_and_couples_the_gradient():
    joints = torch.zeros(2, 15, dtype=torch.float64, requires_grad=True)
    expanded = expand_joints_torch(joints)
    assert expanded.shape == (2, 20)
    expanded[:, 3].sum().backward()  # thumb_j3
    grad = joints.grad.numpy()
    assert grad[:, 2].tolist() == [1.0, 1.0]  # flows into thumb_j2
    assert np.count_nonzero(grad) == 2


def test_masses_sum_to_the_hand_mass():
    assert sum(link.mass_kg for link in LINKS) == pytest.approx(HAND.total_mass_kg)
    assert all(link.mass_kg > 0 for link in LINKS)
    assert all(min(link.inertia_kgm2) > 0 for link in LINKS)


def test_urdf_states_the_table():
    robot = ET.fromstring(hand_urdf())
    joints = {j.get("name"): j for j in robot.findall("joint")}
    revolute = [name for name, j in joints.items() if j.get("type") == "revolute"]
    assert tuple(revolute) == URDF_JOINT_NAMES
    for finger in HAND.fingers:
        j0 = joints[f"{finger.name}_j0"]
        xyz = [float(v) for v in j0.find("origin").get("xyz").split()]
        np.testing.assert_allclose(np.asarray(xyz) * 1000.0, finger.base_position_mm, atol=1e-9)
        mimic = joints[f"{finger.name}_j3"].find("mimic")
        assert mimic.get("joint") == f"{finger.name}_j2" and float(mimic.get("multiplier")) == 1
        limit = joints[f"{finger.name}_j1"].find("limit")
        assert float(limit.get("upper")) == pytest.approx(np.deg2rad(85.0))
        assert float(limit.get("effort")) == pytest.approx(1.15)
    geometry = {child.tag for g in robot.iter("geometry") for child in g}
    assert geometry <= {"box", "capsule", "cylinder"}  # primitive shapes only, no meshes
    frictions = [float(c.get("value")) for c in robot.iter("lateral_friction")]
    assert frictions and set(frictions) == {0.8}
    total = sum(float(m.get("value")) for m in robot.iter("mass"))
    assert total == pytest.approx(1.5)


def test_palm_is_about_the_public_size():
    """The palm link's shapes span roughly the public 125 x 127 x 134 mm (y exactly 127)."""
    palm = LINKS[0]
    corners = []
    for shape in palm.shapes:
        half = (
            np.asarray(shape.size_m) / 2
            if hasattr(shape, "size_m")
            else np.array([shape.radius_m, shape.radius_m, shape.length_m / 2])
        )
        corners += [np.asarray(shape.center_m) - half, np.asarray(shape.center_m) + half]
    extent_mm = 1000.0 * (np.max(corners, axis=0) - np.min(corners, axis=0))
    assert extent_mm[1] == pytest.approx(127.0)
    assert 100.0 < extent_mm[0] < 135.0 and 100.0 < extent_mm[2] < 140.0
