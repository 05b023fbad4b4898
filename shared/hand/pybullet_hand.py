"""Loading and posing the hand in PyBullet, with the j3 = j2 coupling applied.

PyBullet ignores the URDF's `<mimic>`, so anything that moves the simulated hand must set or
drive all 20 joints with each j3 equal to its j2; the functions here do that from the 15 DoF.

Two PyBullet conventions are handled here so that callers need not know them:
- a body's "base position" (`getBasePositionAndOrientation`, `resetBasePositionAndOrientation`)
  is its *centre of mass* frame, not the URDF root frame; `set_base_pose` takes the hand
  base frame (the palm link's URDF frame) and converts;
- `getLinkState` returns the link's CoM frame first and its URDF link frame as
  `worldLinkFramePosition` / `worldLinkFrameOrientation`; `link_frames_world` uses the
  latter, which is what `kinematics.py` computes.

PyBullet loads URDF only from a file, so `load_hand` writes `hand_urdf()` to a temporary
file and removes it after loading.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass

import numpy as np
import pybullet
from lensdff.shared.hand.params import (
    DOF_URDF_SLOT,
    LINK_NAMES,
    NUM_HAND_JOINTS,
    URDF_JOINT_EFFORT_NM,
    URDF_JOINT_NAMES,
    expand_joints,
)
from lensdff.shared.hand.structure import T_PALM_BASE
from lensdff.shared.hand.urdf import hand_urdf
from scipy.spatial.transform import Rotation

logger = logging.getLogger(__name__)


def pose_to_matrix(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """PyBullet position + (x, y, z, w) quaternion -> (4, 4) pose."""
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw)).as_matrix()
    transform[:3, 3] = position
    return transform


def matrix_to_pose(transform: np.ndarray) -> tuple[list[float], list[float]]:
    """(4, 4) pose -> PyBullet position and (x, y, z, w) quaternion."""
    quaternion = Rotation.from_matrix(np.asarray(transform)[:3, :3]).as_quat()
    return list(map(float, transform[:3, 3])), list(map(float, quaternion))


@dataclass(frozen=True)
class PybulletHand:
    """A hand loaded into a PyBullet client."""

    client_id: int
    body_id: int
    joint_index: tuple[int, ...]  # (20,) PyBullet joint index of each URDF_JOINT_NAMES entry
    link_index: tuple[int, ...]  # (L,) PyBullet link index of each LINK_NAMES entry (-1: palm)
    T_base_com: np.ndarray  # (4, 4) the palm's CoM frame (PyBullet's base frame) in the base


def load_hand(
    client_id: int,
    T_world_base: np.ndarray | None = None,
    *,
    fixed_base: bool = True,
    flags: int | None = None,
) -> PybulletHand:
    """Load the hand with its base frame at `T_world_base` (4, 4; identity if None).

    Default flags take masses and inertias from the URDF rather than recomputing them from
    the collision shapes. Self-collision stays off (PyBullet's default), as in the paper's
    evaluation, which has no hand-hand collision terms either.
    """
    if flags is None:
        flags = pybullet.URDF_USE_INERTIA_FROM_FILE
    T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, float)
    position, orientation = matrix_to_pose(T_world_base)
    handle, path = tempfile.mkstemp(prefix="lensdff_hand_", suffix=".urdf")
    try:
        with os.fdopen(handle, "w") as file:
            file.write(hand_urdf())
        body_id = pybullet.loadURDF(
            path,
            basePosition=position,
            baseOrientation=orientation,
            useFixedBase=fixed_base,
            flags=flags,
            physicsClientId=client_id,
        )
    finally:
        os.unlink(path)
    by_joint: dict[str, int] = {}
    by_link: dict[str, int] = {LINK_NAMES[0]: -1}
    for j in range(pybullet.getNumJoints(body_id, physicsClientId=client_id)):
        info = pybullet.getJointInfo(body_id, j, physicsClientId=client_id)
        by_joint[info[1].decode()] = j
        by_link[info[12].decode()] = j  # a PyBullet link index is its parent joint's index
    dynamics = pybullet.getDynamicsInfo(body_id, -1, physicsClientId=client_id)
    hand = PybulletHand(
        client_id=client_id,
        body_id=body_id,
        joint_index=tuple(by_joint[name] for name in URDF_JOINT_NAMES),
        link_index=tuple(by_link[name] for name in LINK_NAMES),
        T_base_com=pose_to_matrix(np.asarray(dynamics[3]), np.asarray(dynamics[4])),
    )
    logger.debug("loaded hand body %d in client %d", body_id, client_id)
    return hand


def set_base_pose(hand: PybulletHand, T_world_base: np.ndarray) -> None:
    """Teleport the hand so that its base frame is at `T_world_base` (4, 4)."""
    position, orientation = matrix_to_pose(np.asarray(T_world_base) @ hand.T_base_com)
    pybullet.resetBasePositionAndOrientation(
        hand.body_id, position, orientation, physicsClientId=hand.client_id
    )


def set_palm_pose(hand: PybulletHand, T_world_palm: np.ndarray) -> None:
    """Teleport the hand so that its palm grasp frame is at `T_world_palm` (4, 4)."""
    set_base_pose(hand, np.asarray(T_world_palm) @ T_PALM_BASE)


def base_pose(hand: PybulletHand) -> np.ndarray:
    """(4, 4) the hand base frame in world, as PyBullet has it now."""
    position, orientation = pybullet.getBasePositionAndOrientation(
        hand.body_id, physicsClientId=hand.client_id
    )
    T_world_com = pose_to_matrix(np.asarray(position), np.asarray(orientation))
    return T_world_com @ np.linalg.inv(hand.T_base_com)


def _check_joints(joints: np.ndarray) -> np.ndarray:
    joints = np.asarray(joints, dtype=float)
    if joints.shape != (NUM_HAND_JOINTS,):
        raise ValueError(f"joints must have shape ({NUM_HAND_JOINTS},), got {joints.shape}")
    return joints


def reset_joints(hand: PybulletHand, joints: np.ndarray) -> None:
    """Set the 15 DoF (radians) instantly, zero velocity; each j3 is set to its j2."""
    values = expand_joints(_check_joints(joints))
    for index, value in zip(hand.joint_index, values, strict=True):
        pybullet.resetJointState(
            hand.body_id, index, float(value), 0.0, physicsClientId=hand.client_id
        )


def drive_joints(hand: PybulletHand, joints: np.ndarray, force_scale: float = 1.0) -> None:
    """Position-control all 20 joints toward the 15 DoF targets (j3's target = j2's), each
    with its maximum effort from the parameter table times `force_scale`."""
    values = expand_joints(_check_joints(joints))
    pybullet.setJointMotorControlArray(
        hand.body_id,
        list(hand.joint_index),
        pybullet.POSITION_CONTROL,
        targetPositions=[float(v) for v in values],
        forces=[float(f) * force_scale for f in URDF_JOINT_EFFORT_NM],
        physicsClientId=hand.client_id,
    )


def read_joints(hand: PybulletHand) -> np.ndarray:
    """(15,) the simulated j0, j1, j2 of every finger (j3 is left out; it should equal j2)."""
    states = pybullet.getJointStates(
        hand.body_id, list(hand.joint_index), physicsClientId=hand.client_id
    )
    return np.array([state[0] for state in states])[DOF_URDF_SLOT]


def link_frames_world(hand: PybulletHand) -> np.ndarray:
    """(L, 4, 4) the URDF frame of every link in LINK_NAMES order, in world."""
    frames = np.empty((len(LINK_NAMES), 4, 4))
    frames[0] = base_pose(hand)
    states = pybullet.getLinkStates(
        hand.body_id,
        list(hand.link_index[1:]),
        computeForwardKinematics=True,
        physicsClientId=hand.client_id,
    )
    for i, state in enumerate(states, start=1):
        frames[i] = pose_to_matrix(np.asarray(state[4]), np.asarray(state[5]))
    return frames
