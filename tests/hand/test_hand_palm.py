"""The palm grasp frame: orthonormal, on the palm's inner face, x into the grasp."""

from __future__ import annotations

import numpy as np
import torch
from lensdff.shared.hand.kinematics import forward_kinematics
from lensdff.shared.hand.model import HandModel
from lensdff.shared.hand.primitives import closed_joints
from lensdff.shared.hand.structure import (
    LINK_INDEX,
    PALM_SHAPES,
    T_BASE_PALM,
    T_PALM_BASE,
    T_world_base_from_palm,
    T_world_palm_from_base,
)


def in_palm_frame(points_base: np.ndarray) -> np.ndarray:
    return points_base @ T_PALM_BASE[:3, :3].T + T_PALM_BASE[:3, 3]


def test_palm_frame_is_a_right_handed_rigid_transform():
    rotation = T_BASE_PALM[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) > 0
    np.testing.assert_allclose(T_BASE_PALM @ T_PALM_BASE, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(np.cross(rotation[:, 0], rotation[:, 1]), rotation[:, 2])


def test_origin_is_the_centre_of_the_palm_inner_face():
    plate = PALM_SHAPES[0]
    origin = T_BASE_PALM[:3, 3]
    assert abs(plate.signed_distance(origin[None])[0]) < 1e-12  # on the plate's surface
    np.testing.assert_allclose(origin[1:], np.asarray(plate.center_m)[1:])  # face centre
    # x points out of the palm: a step along +x leaves the plate, a step back enters it.
    x_axis = T_BASE_PALM[:3, 0]
    assert plate.signed_distance((origin + 0.01 * x_axis)[None])[0] > 0
    assert plate.signed_distance((origin - 0.01 * x_axis)[None])[0] < 0


def test_palm_lies_behind_and_closed_fingers_in_front():
    """The hand's own palm points have x <= 0 in the palm frame; a closing grasp puts the
    fingertips at x > 0, where the object goes."""
    model = HandModel(num_points=512, dtype=torch.float64)
    on_plate = np.abs(PALM_SHAPES[0].signed_distance(model.points_link.numpy())) < 1e-9
    on_plate &= model.link_index.numpy() == 0
    assert in_palm_frame(model.points_link.numpy()[on_plate])[:, 0].max() <= 1e-12
    poses = forward_kinematics(torch.from_numpy(closed_joints("cylindrical"))[None])[0].numpy()
    for finger in ("index", "middle", "ring", "little"):
        tip_palm = in_palm_frame(poses[LINK_INDEX[f"{finger}_tip"], :3, 3][None])[0]
        assert tip_palm[0] > 0.02, finger


def test_y_runs_from_little_finger_to_thumb_and_z_along_fingers():
    poses = forward_kinematics(torch.zeros(1, 15, dtype=torch.float64))[0].numpy()

    def palm(link: str) -> np.ndarray:
        return in_palm_frame(poses[LINK_INDEX[link], :3, 3][None])[0]

    assert palm("little_base")[1] < palm("ring_base")[1] < palm("middle_base")[1]
    assert palm("middle_base")[1] < palm("index_base")[1] < palm("thumb_base")[1]
    assert palm("middle_tip")[2] > palm("middle_base")[2] > 0  # fingers extend along +z
    assert palm("thumb_base")[0] > 0  # the opposed thumb sits in front of the palm


def test_palm_and_base_poses_convert_both_ways():
    T_world_palm = np.eye(4)
    T_world_palm[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_world_palm[:3, 3] = [0.3, 0.1, 0.2]
    T_world_base = T_world_base_from_palm(T_world_palm)
    np.testing.assert_allclose(T_world_palm_from_base(T_world_base), T_world_palm, atol=1e-12)
    model = HandModel(num_points=16, dtype=torch.float64)
    np.testing.assert_allclose(
        model.base_in_world(torch.from_numpy(T_world_palm)[None])[0].numpy(), T_world_base
    )
