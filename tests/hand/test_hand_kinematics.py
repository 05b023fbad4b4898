"""Our FK and pytorch-kinematics agree with PyBullet's link frames; j3 follows j2."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest
import torch
from lensdff.shared.hand import pybullet_hand
from lensdff.shared.hand.kinematics import (
    HandKinematics,
    PkHandKinematics,
    forward_kinematics,
    link_poses_world,
)
from lensdff.shared.hand.params import (
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    LINK_NAMES,
    URDF_JOINT_NAMES,
)
from lensdff.shared.hand.structure import LINK_INDEX, T_BASE_PALM
from scipy.spatial.transform import Rotation

POSITION_TOLERANCE_M = 1e-5
ROTATION_TOLERANCE = 1e-5  # PyBullet reports orientations to about 2e-7


@pytest.fixture(scope="module")
def client():
    client_id = pybullet.connect(pybullet.DIRECT)
    yield client_id
    pybullet.disconnect(client_id)


@pytest.fixture(scope="module")
def hand(client):
    return pybullet_hand.load_hand(client)


def random_joints(count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(JOINT_LOWER_RAD, JOINT_UPPER_RAD, (count, 15))


def random_pose(rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    pose[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    return pose


def test_fk_matches_pybullet_link_frames_over_100_configurations(hand):
    joints = random_joints(100)
    ours = HandKinematics(torch.float64)(torch.from_numpy(joints)).numpy()
    pk = PkHandKinematics(torch.float64)(torch.from_numpy(joints)).numpy()
    assert ours.shape == (100, len(LINK_NAMES), 4, 4)
    for b in range(len(joints)):
        pybullet_hand.reset_joints(hand, joints[b])
        frames = pybullet_hand.link_frames_world(hand)
        for fk in (ours, pk):
            np.testing.assert_allclose(fk[b, :, :3, 3], frames[:, :3, 3], atol=POSITION_TOLERANCE_M)
            np.testing.assert_allclose(fk[b, :, :3, :3], frames[:, :3, :3], atol=ROTATION_TOLERANCE)


def test_hand_placed_anywhere_in_pybullet(client):
    """Base and palm placement go through PyBullet's CoM-frame base correctly."""
    rng = np.random.default_rng(3)
    T_world_base = random_pose(rng)
    hand = pybullet_hand.load_hand(client, T_world_base)
    joints = random_joints(1, seed=4)[0]
    pybullet_hand.reset_joints(hand, joints)
    expected = link_poses_world(
        torch.from_numpy(joints)[None], torch.from_numpy(T_world_base @ T_BASE_PALM)[None]
    )[0].numpy()
    np.testing.assert_allclose(
        pybullet_hand.link_frames_world(hand)[:, :3, 3], expected[:, :3, 3], atol=1e-6
    )
    T_world_palm = random_pose(rng)
    pybullet_hand.set_palm_pose(hand, T_world_palm)
    np.testing.assert_allclose(pybullet_hand.base_pose(hand) @ T_BASE_PALM, T_world_palm, atol=1e-6)
    pybullet.removeBody(hand.body_id, physicsClientId=client)


def test_j3_is_set_to_j2_in_pybullet(hand):
    joints = random_joints(1, seed=1)[0]
    pybullet_hand.reset_joints(hand, joints)
    states = pybullet.getJointStates(
        hand.body_id, list(hand.joint_index), physicsClientId=hand.client_id
    )
    values = dict(zip(URDF_JOINT_NAMES, (s[0] for s in states), strict=True))
    for finger in ("thumb", "index", "middle", "ring", "little"):
        assert values[f"{finger}_j3"] == pytest.approx(values[f"{finger}_j2"])
    np.testing.assert_allclose(pybullet_hand.read_joints(hand), joints)


def test_driving_keeps_j3_with_j2():
    """Position control from the 15 DoF closes the hand with each j3 tracking its j2."""
    client = pybullet.connect(pybullet.DIRECT)  # alone: another hand here would collide
    hand = pybullet_hand.load_hand(client)
    pybullet.setGravity(0, 0, 0, physicsClientId=client)
    target = np.tile(np.deg2rad([0.0, 40.0, 30.0]), 5)
    pybullet_hand.reset_joints(hand, np.zeros(15))
    for _ in range(240):
        pybullet_hand.drive_joints(hand, target)
        pybullet.stepSimulation(physicsClientId=client)
    states = pybullet.getJointStates(hand.body_id, list(hand.joint_index), physicsClientId=client)
    values = np.array([s[0] for s in states]).reshape(5, 4)
    np.testing.assert_allclose(values[:, 3], values[:, 2], atol=np.deg2rad(1.0))
    np.testing.assert_allclose(pybullet_hand.read_joints(hand), target, atol=np.deg2rad(2.0))
    pybullet.disconnect(client)


def test_distal_link_turns_by_j1_plus_twice_j2():
    """The coupling in our FK: the distal link is rotated by j1 + j2 + j3 = j1 + 2 j2."""
    joints = torch.zeros(1, 15, dtype=torch.float64)
    joints[0, 4], joints[0, 5] = 0.3, 0.2  # index j1, j2
    poses = forward_kinematics(joints)[0]
    relative = poses[LINK_INDEX["index_base"], :3, :3].T @ poses[LINK_INDEX["index_distal"], :3, :3]
    expected = Rotation.from_rotvec([0.0, 0.3 + 2 * 0.2, 0.0]).as_matrix()
    np.testing.assert_allclose(relative.numpy(), expected, atol=1e-12)


def test_fingertips_are_at_the_finger_length_when_open():
    poses = forward_kinematics(torch.zeros(1, 15, dtype=torch.float64))[0].numpy()
    for finger in ("thumb", "index", "middle", "ring", "little"):
        base = poses[LINK_INDEX[f"{finger}_base"], :3, 3]
        tip = poses[LINK_INDEX[f"{finger}_tip"], :3, 3]
        assert np.linalg.norm(tip - base) == pytest.approx(0.055 + 0.025 + 0.030)
    # The four fingers extend along +z of the hand base frame.
    direction = poses[LINK_INDEX["middle_tip"], :3, 3] - poses[LINK_INDEX["middle_base"], :3, 3]
    np.testing.assert_allclose(direction / np.linalg.norm(direction), [0, 0, 1], atol=1e-12)


def test_flexion_curls_toward_the_palm_side():
    joints = torch.zeros(1, 15, dtype=torch.float64)
    joints[0, 7] = 0.5  # middle j1
    tip = forward_kinematics(joints)[0, LINK_INDEX["middle_tip"], :3, 3]
    assert tip[0] > 0.04  # toward +x, the palm normal


def test_fk_is_differentiable():
    joints = torch.from_numpy(random_joints(3, seed=2)).requires_grad_(True)
    kinematics = HandKinematics(torch.float64)
    assert torch.autograd.gradcheck(lambda q: kinematics(q)[..., :3, :], (joints,))


def test_float32_matches_float64():
    joints = random_joints(10, seed=5)
    single = forward_kinematics(torch.tensor(joints, dtype=torch.float32))
    double = forward_kinematics(torch.from_numpy(joints))
    assert single.dtype == torch.float32
    np.testing.assert_allclose(single.numpy(), double.numpy(), atol=1e-6)


def test_bad_joint_shapes_are_refused():
    with pytest.raises(ValueError, match="15"):
        forward_kinematics(torch.zeros(2, 20))
    with pytest.raises(ValueError, match="15"):
        pybullet_hand._check_joints(np.zeros(20))
