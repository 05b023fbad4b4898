"""The 24-D grasp vector converts exactly to and from (joints, R, t) and T_world_palm."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from lensdff.shared.hand import grasp
from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_UPPER_RAD
from scipy.spatial.transform import Rotation

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
unit_interval = arrays(np.float64, 15, elements=st.floats(0.0, 1.0))
quaternions = arrays(np.float64, 4, elements=st.floats(-1.0, 1.0)).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
translations = arrays(np.float64, 3, elements=st.floats(-2.0, 2.0))


def joints_from(fraction: np.ndarray) -> np.ndarray:
    return JOINT_LOWER_RAD + fraction * (JOINT_UPPER_RAD - JOINT_LOWER_RAD)


@settings(max_examples=100, deadline=None)
@given(unit_interval, quaternions, translations)
def test_numpy_round_trip(fraction, quaternion, translation):
    joints = joints_from(fraction)
    rotation = Rotation.from_quat(quaternion).as_matrix()
    vector = grasp.pack_grasp_np(joints, rotation, translation)
    assert vector.shape == (24,)
    np.testing.assert_array_equal(vector[:15], joints)
    np.testing.assert_array_equal(vector[15:18], translation)
    np.testing.assert_array_equal(vector[18:], np.concatenate([rotation[:, 0], rotation[:, 1]]))
    joints_back, rotation_back, translation_back = grasp.unpack_grasp_np(vector)
    np.testing.assert_array_equal(joints_back, joints)
    np.testing.assert_array_equal(translation_back, translation)
    np.testing.assert_allclose(rotation_back, rotation, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(unit_interval, quaternions, translations)
def test_torch_round_trip_through_the_pose_matches_numpy(fraction, quaternion, translation):
    joints = joints_from(fraction)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(quaternion).as_matrix()
    pose[:3, 3] = translation
    vector = grasp.grasp_from_pose(torch.from_numpy(joints), torch.from_numpy(pose))
    np.testing.assert_array_equal(vector.numpy(), grasp.grasp_from_pose_np(joints, pose))
    joints_back, pose_back = grasp.pose_from_grasp(vector)
    np.testing.assert_array_equal(joints_back.numpy(), joints)
    np.testing.assert_allclose(pose_back.numpy(), pose, atol=1e-12)
    _, pose_back_np = grasp.pose_from_grasp_np(vector.numpy())
    np.testing.assert_allclose(pose_back_np, pose_back.numpy(), atol=1e-14)


@settings(max_examples=100, deadline=None)
@given(
    arrays(np.float64, 6, elements=finite).filter(
        lambda a: (
            np.linalg.norm(a[:3]) > 1e-2
            and np.linalg.norm(np.cross(a[:3], a[3:])) > 1e-2 * np.linalg.norm(a[:3])
        )
    )
)
def test_any_6d_vector_gives_a_rotation_and_is_idempotent(rotation_6d):
    rotation = grasp.matrix_from_rotation_6d_np(rotation_6d)
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) > 0
    # Gram-Schmidt keeps the first column's direction and the plane of the first two.
    np.testing.assert_allclose(rotation[:, 0], rotation_6d[:3] / np.linalg.norm(rotation_6d[:3]))
    again = grasp.matrix_from_rotation_6d_np(grasp.rotation_6d_from_matrix_np(rotation))
    np.testing.assert_allclose(again, rotation, atol=1e-12)
    torch_rotation = grasp.matrix_from_rotation_6d(torch.from_numpy(rotation_6d))
    np.testing.assert_allclose(torch_rotation.numpy(), rotation, atol=1e-12)


def test_batched_and_differentiable():
    vectors = torch.randn(5, 7, 24, dtype=torch.float64, requires_grad=True)
    joints, rotation, translation = grasp.unpack_grasp(vectors)
    assert joints.shape == (5, 7, 15) and rotation.shape == (5, 7, 3, 3)
    assert translation.shape == (5, 7, 3)
    assert torch.autograd.gradcheck(
        lambda g: grasp.pose_from_grasp(g)[1], (vectors[:2, :2].detach().requires_grad_(True),)
    )
    (rotation.sum() + translation.sum() + joints.sum()).backward()
    assert torch.isfinite(vectors.grad).all()


def test_wrong_length_is_refused():
    with pytest.raises(ValueError, match="24"):
        grasp.unpack_grasp_np(np.zeros(23))
