"""Hand surface points: count, determinism, on the collision shapes, posed by the FK."""

from __future__ import annotations

import numpy as np
import torch
from lensdff.shared.hand.kinematics import forward_kinematics
from lensdff.shared.hand.model import HandModel, hand_points_world
from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_UPPER_RAD, LINK_NAMES
from lensdff.shared.hand.structure import LINKS
from lensdff.shared.hand.surface import (
    all_shapes,
    farthest_point_sampling,
    sample_surface_points,
)


def test_count_and_link_indices():
    for count in (64, 512):
        surface = sample_surface_points(count)
        assert surface.points_link.shape == (count, 3)
        assert surface.link_index.shape == surface.shape_index.shape == (count,)
        assert surface.link_index.min() >= 0 and surface.link_index.max() < len(LINK_NAMES)
    links_with_shapes = {i for i, link in enumerate(LINKS) if link.shapes}
    assert set(sample_surface_points(512).link_index.tolist()) == links_with_shapes


def test_deterministic_for_a_seed():
    first = sample_surface_points.__wrapped__(128, seed=7)  # bypass the cache
    again = sample_surface_points.__wrapped__(128, seed=7)
    other = sample_surface_points.__wrapped__(128, seed=8)
    np.testing.assert_array_equal(first.points_link, again.points_link)
    np.testing.assert_array_equal(first.link_index, again.link_index)
    assert not np.array_equal(first.points_link, other.points_link)


def test_points_lie_on_their_shape_and_inside_no_other():
    surface = sample_surface_points(512)
    for i, (link, shape_index) in enumerate(
        zip(surface.link_index, surface.shape_index, strict=True)
    ):
        shape = LINKS[link].shapes[shape_index]
        distance = shape.signed_distance(surface.points_link[i : i + 1])[0]
        assert abs(distance) < 1e-9, (LINK_NAMES[link], distance)
    # In the open hand no point is buried inside another shape.
    poses = forward_kinematics(torch.zeros(1, 15, dtype=torch.float64))[0].numpy()
    points_base = (
        np.einsum("nij,nj->ni", poses[surface.link_index, :3, :3], surface.points_link)
        + poses[surface.link_index, :3, 3]
    )
    for link, _, shape in all_shapes():
        local = (points_base - poses[link, :3, 3]) @ poses[link, :3, :3]
        assert shape.signed_distance(local).min() > -1e-6


def test_farthest_point_sampling_spreads_points():
    rng = np.random.default_rng(0)
    cloud = rng.uniform(size=(2000, 3))
    chosen = farthest_point_sampling(cloud, 50)
    assert len(set(chosen.tolist())) == 50

    def min_gap(points):
        gaps = np.linalg.norm(points[:, None] - points[None], axis=-1)
        return gaps[~np.eye(len(points), dtype=bool)].min()

    assert min_gap(cloud[chosen]) > 2 * min_gap(cloud[rng.choice(2000, 50, replace=False)])


def test_posed_points_follow_the_links_and_palm_pose():
    model = HandModel(num_points=256, dtype=torch.float64)
    joints = torch.from_numpy(
        np.random.default_rng(1).uniform(JOINT_LOWER_RAD, JOINT_UPPER_RAD, (3, 15))
    )
    T_world_palm = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    T_world_palm[:, :3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    points_world = model.surface_points_world(joints, T_world_palm)
    assert points_world.shape == (3, 256, 3)
    # Each point keeps its link-frame coordinates under that link's world pose.
    poses = model.link_poses_world(joints, T_world_palm)
    link = model.link_index
    local = torch.einsum(
        "bnji,bnj->bni", poses[:, link, :3, :3], points_world - poses[:, link, :3, 3]
    )
    torch.testing.assert_close(local, model.points_link.expand(3, -1, -1))


def test_points_are_differentiable_in_joints_and_pose():
    joints = torch.full((2, 15), 0.2, dtype=torch.float64, requires_grad=True)
    T_world_palm = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1).requires_grad_(True)
    points_world = hand_points_world(joints, T_world_palm, num_points=64)
    assert points_world.shape == (2, 64, 3)
    points_world.sum().backward()
    assert torch.isfinite(joints.grad).all() and joints.grad.abs().sum() > 0
    assert T_world_palm.grad.abs().sum() > 0
