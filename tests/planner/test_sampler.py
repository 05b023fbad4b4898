"""The normal-based grasp sampler: frames, placement, joints, table, errors."""

from __future__ import annotations

import numpy as np
import pytest
from lensdff.planner.sampler import (
    APPROACH_TILT_RAD,
    GRASP_CENTRE_PALM_M,
    SamplerConfig,
    estimate_normals,
    hand_min_height,
    sample_grasps,
)
from lensdff.shared.errors import BadRequestError
from lensdff.shared.hand import primitive_mapping
from lensdff.shared.messages import PRIMITIVES

CAN_RADIUS_M = 0.033
CAN_HEIGHT_M = 0.10
NO_NOISE = SamplerConfig(translation_noise_m=0.0, rotation_noise_rad=0.0, back_side_fraction=0.0)


def can_cloud(count: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An upright can standing on z = 0 at the origin: points (N, 3), outward normals."""
    rng = np.random.default_rng(seed)
    side = int(count * 0.8)
    angle = rng.uniform(0.0, 2 * np.pi, side)
    height = rng.uniform(0.0, CAN_HEIGHT_M, side)
    radial = np.stack([np.cos(angle), np.sin(angle), np.zeros(side)], axis=1)
    side_points = radial * CAN_RADIUS_M + np.stack([0 * height, 0 * height, height], axis=1)
    top = count - side
    r = CAN_RADIUS_M * np.sqrt(rng.uniform(0.0, 1.0, top))
    a = rng.uniform(0.0, 2 * np.pi, top)
    top_points = np.stack([r * np.cos(a), r * np.sin(a), np.full(top, CAN_HEIGHT_M)], axis=1)
    points = np.concatenate([side_points, top_points])
    normals = np.concatenate([radial, np.tile([0.0, 0.0, 1.0], (top, 1))])
    return points, normals


BOX_SIZE_M = (0.16, 0.09, 0.04)  # a flat box (x, y, z), thinnest along z


def box_cloud(count: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A box centred at the origin, sides BOX_SIZE_M along the world axes: points (N, 3) on
    its faces (as many per area), outward normals (N, 3)."""
    rng = np.random.default_rng(seed)
    half = np.asarray(BOX_SIZE_M) / 2.0
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    axis = rng.choice(3, size=count, p=areas / areas.sum())
    sign = np.where(rng.random(count) < 0.5, -1.0, 1.0)
    points = rng.uniform(-half, half, size=(count, 3))
    points[np.arange(count), axis] = sign * half[axis]
    normals = np.zeros((count, 3))
    normals[np.arange(count), axis] = sign
    return points, normals


def test_frames_are_rotations_and_joints_come_from_the_primitive() -> None:
    points, normals = can_cloud()
    for primitive in PRIMITIVES:
        grasps = sample_grasps(points, normals, primitive, 16, rng=1)
        mapping = primitive_mapping(primitive)
        assert grasps.T_world_palm.shape == (16, 4, 4)
        assert grasps.joints.shape == (16, 15)
        assert grasps.command.shape == (16, mapping.command_dim)
        rotation = grasps.T_world_palm[:, :3, :3]
        np.testing.assert_allclose(
            rotation @ rotation.transpose(0, 2, 1), np.tile(np.eye(3), (16, 1, 1)), atol=1e-9
        )
        np.testing.assert_allclose(np.linalg.det(rotation), 1.0, atol=1e-9)
        np.testing.assert_allclose(grasps.T_world_palm[:, 3], [[0, 0, 0, 1]] * 16)
        assert np.all(grasps.command >= 0.0)
        assert np.all(grasps.command <= SamplerConfig().max_initial_command)
        assert np.all(grasps.joints >= mapping.lower - 1e-12)
        assert np.all(grasps.joints <= mapping.upper + 1e-12)


def test_palm_faces_the_object_along_the_normal_and_y_follows_the_longest_side() -> None:
    points, normals = can_cloud()
    grasps = sample_grasps(points, normals, "cylindrical", 64, rng=2, config=NO_NOISE)
    x_axis = grasps.T_world_palm[:, :3, 0]
    y_axis = grasps.T_world_palm[:, :3, 1]
    index = [np.flatnonzero(np.all(points == p, axis=1))[0] for p in grasps.surface_point]
    np.testing.assert_allclose(x_axis, -normals[index], atol=1e-9)
    on_side = np.abs(x_axis[:, 2]) < 0.1
    assert on_side.sum() > 20
    # The can's longest side is its height (0.10 m > 0.066 m): y is vertical, either sign.
    np.testing.assert_allclose(np.abs(y_axis[on_side, 2]), 1.0, atol=0.01)
    assert {1.0, -1.0} <= set(np.sign(y_axis[on_side, 2]).round())
    # From the top the vertical side is along x, so y takes the next side (horizontal).
    on_top = x_axis[:, 2] < -0.9
    assert on_top.any() and np.all(np.abs(y_axis[on_top, 2]) < 0.05)


def test_cylindrical_wrap_on_the_side_matches_the_known_good_geometry() -> None:
    """tests/grasps.py: the can's axis 36 mm in front of the palm, 55 mm along the fingers."""
    points, normals = can_cloud()
    grasps = sample_grasps(points, normals, "cylindrical", 64, rng=3, config=NO_NOISE)
    centre_palm = np.asarray(GRASP_CENTRE_PALM_M["cylindrical"])
    for T, surface in zip(grasps.T_world_palm, grasps.surface_point, strict=True):
        if abs(T[2, 0]) > 0.1 or not 0.03 < surface[2] < 0.07:
            continue  # side grasps away from the rims see the full diameter
        axis_point = np.array([0.0, 0.0, surface[2]])
        axis_palm = T[:3, :3].T @ (axis_point - T[:3, 3])
        assert axis_palm[0] == pytest.approx(centre_palm[0], abs=0.004)
        assert axis_palm[2] == pytest.approx(centre_palm[2], abs=1e-6)


def test_lumbrical_approaches_a_box_edge_on_with_the_jaw_tilt() -> None:
    """The lumbrical's jaw (fingers over a thumb rising toward them) spans the box's thin
    side: only the narrow faces are approached, along the jaw's opening, not the palm x."""
    points, normals = box_cloud()
    grasps = sample_grasps(points, normals, "lumbrical", 64, rng=11, config=NO_NOISE)
    index = [np.flatnonzero(np.all(points == p, axis=1))[0] for p in grasps.surface_point]
    assert np.all(np.abs(normals[index, 2]) < 0.5)  # never a large face (thin side along z)
    tilt = APPROACH_TILT_RAD["lumbrical"]
    assert np.deg2rad(10.0) < tilt < np.deg2rad(30.0)
    rotation = grasps.T_world_palm[:, :3, :3]
    approach_palm = np.einsum("nji,nj->ni", rotation, -normals[index])
    np.testing.assert_allclose(
        approach_palm, np.tile([np.cos(tilt), 0.0, np.sin(tilt)], (64, 1)), atol=1e-9
    )
    # The grasp centre lies behind the targeted point along that line of approach.
    surface_palm = np.einsum(
        "nji,nj->ni", rotation, grasps.surface_point - grasps.T_world_palm[:, :3, 3]
    )
    to_centre = np.asarray(GRASP_CENTRE_PALM_M["lumbrical"]) - surface_palm
    along = to_centre @ np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    assert np.all(along > 0.0)
    unclipped = surface_palm[:, 0] > SamplerConfig().palm_gap_m + 1e-9
    assert unclipped.sum() > 32
    np.testing.assert_allclose(
        np.linalg.norm(np.cross(to_centre[unclipped], approach_palm[unclipped]), axis=1),
        0.0,
        atol=1e-9,
    )


def test_other_primitives_approach_any_face_along_the_palm_x() -> None:
    points, normals = box_cloud()
    grasps = sample_grasps(points, normals, "pinch", 64, rng=12, config=NO_NOISE)
    index = [np.flatnonzero(np.all(points == p, axis=1))[0] for p in grasps.surface_point]
    assert np.any(np.abs(normals[index, 2]) > 0.99)  # the large faces too
    np.testing.assert_allclose(grasps.T_world_palm[:, :3, 0], -normals[index], atol=1e-9)


def test_back_side_samples_approach_along_the_normal() -> None:
    points, normals = can_cloud()
    config = SamplerConfig(translation_noise_m=0.0, rotation_noise_rad=0.0, back_side_fraction=1.0)
    grasps = sample_grasps(points, normals, "pinch", 8, rng=4, config=config)
    assert grasps.back_side.all()
    index = [np.flatnonzero(np.all(points == p, axis=1))[0] for p in grasps.surface_point]
    np.testing.assert_allclose(grasps.T_world_palm[:, :3, 0], normals[index], atol=1e-9)


def test_noise_moves_and_turns_the_palm() -> None:
    points, normals = can_cloud()
    exact = sample_grasps(points, normals, "cylindrical", 32, rng=5, config=NO_NOISE)
    noisy = sample_grasps(
        points, normals, "cylindrical", 32, rng=5, config=SamplerConfig(back_side_fraction=0.0)
    )
    shift = np.linalg.norm(noisy.T_world_palm[:, :3, 3] - exact.T_world_palm[:, :3, 3], axis=1)
    assert 0.002 < np.median(shift) < 0.06
    turn = np.einsum("nij,nij->n", noisy.T_world_palm[:, :3, :3], exact.T_world_palm[:, :3, :3])
    assert np.all(turn < 3.0 - 1e-6)


def test_same_seed_same_grasps() -> None:
    points, normals = can_cloud()
    first = sample_grasps(points, normals, "tripod", 10, rng=7)
    second = sample_grasps(points, normals, "tripod", 10, rng=7)
    np.testing.assert_array_equal(first.T_world_palm, second.T_world_palm)
    np.testing.assert_array_equal(first.joints, second.joints)


def test_table_check_keeps_the_hand_above_the_table() -> None:
    points, normals = can_cloud()
    free = sample_grasps(points, normals, "cylindrical", 40, rng=8)
    assert np.any(hand_min_height(free.T_world_palm, free.joints) < 0.0)  # the check matters
    grasps = sample_grasps(points, normals, "cylindrical", 40, rng=8, table_z=0.0)
    assert len(grasps) == 40
    clearance = SamplerConfig().table_clearance_m
    assert np.all(hand_min_height(grasps.T_world_palm, grasps.joints) >= clearance)


def test_estimated_normals_point_out_of_a_sphere() -> None:
    rng = np.random.default_rng(9)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centre = np.array([0.3, -0.1, 0.2])
    normals = estimate_normals(centre + 0.05 * directions)
    assert np.median(np.sum(normals * directions, axis=1)) > 0.99
    viewpoint = centre + np.array([0.0, 0.0, 1.0])
    toward_camera = estimate_normals(centre + 0.05 * directions, viewpoint_world=viewpoint)
    assert np.all(np.sum(toward_camera * (viewpoint - centre - 0.05 * directions), axis=1) >= 0)


def test_sampling_without_normals_estimates_them() -> None:
    points, _ = can_cloud()
    grasps = sample_grasps(points, None, "cylindrical", 16, rng=10, config=NO_NOISE)
    to_axis = -grasps.surface_point.copy()
    to_axis[:, 2] = 0.0
    side = np.linalg.norm(to_axis, axis=1) > 0.03
    facing = np.sum(grasps.T_world_palm[side, :3, 0] * to_axis[side], axis=1)
    assert np.all(facing > 0.0)  # the palm x points into the can


@pytest.mark.parametrize(
    ("points", "normals", "primitive", "n", "match"),
    [
        (np.zeros((0, 3)), None, "pinch", 4, "empty"),
        (np.random.default_rng(0).normal(size=(19, 3)), None, "pinch", 4, "19 points; .* 20"),
        (np.zeros((30, 2)), None, "pinch", 4, r"shape \(N, 3\)"),
        (np.full((30, 3), np.nan), None, "pinch", 4, "NaN"),
        (np.zeros((30, 3)), np.ones((29, 3)), "pinch", 4, r"normals have shape \(29, 3\)"),
        (np.zeros((30, 3)), np.zeros((30, 3)), "pinch", 4, "zero-length"),
        (np.zeros((30, 3)), None, "power", 4, "unknown grasp primitive"),
        (np.zeros((30, 3)), None, "pinch", 0, "at least 1"),
    ],
)
def test_bad_input_is_a_bad_request(points, normals, primitive, n, match) -> None:
    with pytest.raises(BadRequestError, match=match):
        sample_grasps(points, normals, primitive, n, rng=0)
