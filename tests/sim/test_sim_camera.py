"""RGB-D rendering: intrinsics and extrinsics conventions, depth, noise, view sets, masks."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest
from lensdff.shared.messages import Observation, Scene
from lensdff.shared.sim import camera as cam
from lensdff.shared.sim.bullet import load_object, load_table
from lensdff.shared.sim.objects import default_library
from lensdff.shared.sim.scene import build_world, direct_client, make_scene

SMALL = cam.CameraIntrinsics.d435(160, 120)  # masks and visibility checks need no detail


def back_project(observation: Observation, mask: np.ndarray) -> np.ndarray:
    """World points `(N, 3)` of the masked pixels with depth."""
    v, u = np.nonzero(mask & (observation.depth_m > 0))
    z = observation.depth_m[v, u].astype(np.float64)
    K = observation.K
    points_camera = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    T = observation.T_world_camera
    return points_camera @ T[:3, :3].T + T[:3, 3]


def test_intrinsics_and_projection_matrix_round_trip():
    for camera in (
        cam.CameraIntrinsics.d435(),
        SMALL,
        cam.CameraIntrinsics(200, 150, 300, 310, 90.3, 80.7),
    ):
        projection = cam.projection_matrix_from_K(camera.K, camera.width, camera.height, 0.01, 3.0)
        assert np.allclose(
            cam.K_from_projection_matrix(projection, camera.width, camera.height), camera.K
        )


def test_d435_defaults_and_scaling_keep_the_field_of_view():
    full = cam.CameraIntrinsics.d435()
    assert np.allclose(full.K, [[615, 0, 320], [0, 615, 240], [0, 0, 1]])
    half = cam.CameraIntrinsics.d435(320, 240)
    assert half.fx == pytest.approx(307.5) and half.cx == pytest.approx(159.75)
    assert half.min_half_fov_rad == pytest.approx(full.min_half_fov_rad)


def test_look_at_matches_pybullets_own_view_matrix():
    eye, target = np.array([0.5, -0.2, 0.4]), np.array([0.0, 0.05, 0.1])
    T_world_camera = cam.look_at(eye, target)
    assert np.allclose(T_world_camera[:3, :3].T @ T_world_camera[:3, :3], np.eye(3))
    assert np.linalg.det(T_world_camera[:3, :3]) == pytest.approx(1.0)
    forward = (target - eye) / np.linalg.norm(target - eye)
    assert np.allclose(T_world_camera[:3, 2], forward)  # OpenCV: z looks at the target
    assert T_world_camera[2, 1] < 0  # image y (down) points down in the world
    theirs = pybullet.computeViewMatrix(eye.tolist(), target.tolist(), [0, 0, 1])
    assert np.allclose(cam.T_world_camera_from_view_matrix(theirs), T_world_camera, atol=1e-6)
    assert np.allclose(cam.view_matrix_from_T_world_camera(T_world_camera), theirs, atol=1e-6)


def test_depth_buffer_converts_to_metres_with_zero_background():
    near, far = 0.01, 3.0
    z = np.array([[0.2, 0.5], [1.7, far]])
    buffer = (1 / near - 1 / z) / (1 / near - 1 / far)
    depth = cam.depth_buffer_to_depth_m(buffer, near, far)
    assert depth.dtype == np.float32
    assert np.allclose(depth, [[0.2, 0.5], [1.7, 0.0]], atol=1e-6)


@pytest.fixture(scope="module")
def can_scene() -> Scene:
    return make_scene(3, ["soup can"])


@pytest.mark.parametrize("camera", [cam.CameraIntrinsics.d435(), SMALL], ids=["640x480", "160x120"])
def test_back_projected_depth_lies_on_the_true_can_surface(can_scene, camera):
    """Intrinsics, extrinsics and depth agree: every can pixel lands on the can, table on z=0."""
    item = can_scene.objects[0]
    can = default_library().build(item.category, item.seed)
    radius, height = can.extents_m[0] / 2, can.extents_m[2]
    with direct_client() as client:
        build_world(can_scene, client)
        for T_world_camera in cam.demo_views(can_scene, "soup can", camera=camera)[:2]:
            observation = cam.render_observation(client, T_world_camera, camera)
            truth = cam.render_ground_truth_mask(client, T_world_camera, camera)
            mask = truth.mask("soup can")
            assert mask.sum() > 100
            points_object = (
                back_project(observation, mask) - item.T_world_object[:3, 3]
            ) @ item.T_world_object[:3, :3]
            r = np.linalg.norm(points_object[:, :2], axis=1)
            off_surface = np.minimum(
                np.abs(r - radius)
                + np.maximum(0, -points_object[:, 2])
                + np.maximum(0, points_object[:, 2] - height),
                np.abs(points_object[:, 2] - height) + np.maximum(0, r - radius),
            )
            assert np.median(off_surface) < 0.0005
            assert off_surface.max() < 0.003
            table = (truth.object_index < 0) & (observation.depth_m > 0)
            table_z = back_project(observation, table)[:, 2]
            assert np.abs(table_z - can_scene.table_height_m).max() < 0.001


def test_rendered_pixels_land_where_K_says_within_a_tenth_of_a_pixel():
    """A box seen from straight above: mask centroid vs the projected centre of its top face."""
    gum = default_library().build("gum package", 0)
    offsets_px = []
    with direct_client() as client:
        loaded = load_object(gum, client, np.eye(4))
        for k in range(12):
            T_world_object = np.eye(4)
            T_world_object[:2, 3] = [0.00031 * k, 0.00017 * k]
            pybullet.resetBasePositionAndOrientation(
                loaded.body_id,
                (T_world_object @ loaded.T_object_inertial)[:3, 3].tolist(),
                [0, 0, 0, 1],
                physicsClientId=client,
            )
            T_world_camera = cam.look_at([1e-4, 0.0, 0.4], [0.0, 0.0, 0.0])
            v, u = np.nonzero(
                cam.render_ground_truth_mask(client, T_world_camera, SMALL).mask("gum package")
            )
            top_center_world = np.append(T_world_object[:3, 3] + [0, 0, gum.extents_m[2]], 1.0)
            p = (np.linalg.inv(T_world_camera) @ top_center_world)[:3]
            projected = (SMALL.K @ p)[:2] / p[2]
            offsets_px.append([u.mean() - projected[0], v.mean() - projected[1]])
    assert np.abs(np.mean(offsets_px, axis=0)).max() < 0.1


SCENES = [(21, ["mug", "banana", "drill"]), (22, None), (23, ["bowl", "hammer", "strawberry"])]


@pytest.mark.parametrize(("seed", "names"), SCENES)
def test_target_is_visible_in_every_demo_view_and_the_first_test_view(seed, names):
    scene = make_scene(seed, names)
    with direct_client() as client:
        build_world(scene, client)
        for item in scene.objects:
            demo = cam.demo_views(scene, item.name, camera=SMALL)
            first_test = cam.test_views(scene, item.name, camera=SMALL)[0]
            assert len(demo) == 4
            for T_world_camera in demo + [first_test]:
                assert (
                    cam.render_ground_truth_mask(client, T_world_camera, SMALL)
                    .mask(item.name)
                    .sum()
                    > 20
                ), item.name
        everything = cam.test_views(scene, None, camera=SMALL)[0]
        assert cam.render_ground_truth_mask(client, everything, SMALL).object_names


def meeting_point(poses: list[np.ndarray]) -> np.ndarray:
    """The point nearest to every camera's optical axis (least squares), `(3,)`."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for T in poses:
        projector = np.eye(3) - np.outer(T[:3, 2], T[:3, 2])
        A += projector
        b += projector @ T[:3, 3]
    return np.linalg.solve(A, b)


def test_view_sets_circle_the_target_from_the_robots_side_first():
    scene = make_scene(21, ["mug", "banana", "drill"])
    item = scene.objects[0]
    mug = default_library().build(item.category, item.seed)
    mug_center = (item.T_world_object @ np.append(mug.bounds_m.mean(axis=0), 1.0))[:3]
    demo = cam.demo_views(scene, "mug")
    center = meeting_point(demo)
    assert np.linalg.norm(center - mug_center) < 1e-6  # every demo camera looks at the mug
    eyes = np.array([T[:3, 3] for T in demo])
    distances = np.linalg.norm(eyes - center, axis=1)
    assert np.allclose(distances, distances[0]) and distances[0] >= 0.35
    azimuths = np.sort(np.degrees(np.arctan2(eyes[:, 1] - center[1], eyes[:, 0] - center[0])) % 360)
    assert np.allclose(np.diff(azimuths), 90.0)
    tests = cam.test_views(scene, "mug")
    assert len(tests) >= 4
    assert np.linalg.norm(meeting_point(tests) - mug_center) < 1e-6
    assert tests[0][0, 3] < center[0]  # robot on the -x side
    assert all(T[2, 3] > scene.table_height_m + 0.1 for T in demo + tests)


def test_observation_is_a_valid_message_with_the_table_outside_the_masks():
    scene = make_scene(8, ["mug", "hammer"])
    with direct_client() as client:
        build_world(scene, client)
        T_world_camera = cam.test_views(scene, "mug", camera=SMALL)[0]
        observation = cam.render_observation(client, T_world_camera, SMALL)
        truth = cam.render_ground_truth_mask(client, T_world_camera, SMALL)
    assert isinstance(observation, Observation)
    assert observation.rgb.shape == (120, 160, 3) and observation.rgb.dtype == np.uint8
    assert observation.depth_m.shape == (120, 160) and observation.depth_m.dtype == np.float32
    assert np.array_equal(observation.K, SMALL.K)
    assert set(truth.object_names) <= {"mug", "hammer"}
    assert truth.mask("mug", "body").sum() > 0
    assert not truth.mask("mug", "no such part").any()
    mug_colour = np.array(default_library().build("mug", scene.objects[0].seed).colour_rgb)
    seen = observation.rgb[truth.mask("mug", "body")].astype(float).mean(axis=0)
    assert np.abs(seen - mug_colour).max() < 90  # shaded, but the mug's colour


def test_observe_renders_each_pose_in_a_private_client():
    scene = make_scene(8, ["mug", "hammer"])
    poses = cam.demo_views(scene, "mug", n=2, camera=SMALL)
    views = cam.observe(scene, poses, SMALL)
    assert len(views) == 2 and all(
        np.array_equal(v.T_world_camera, T) for v, T in zip(views, poses, strict=True)
    )


def test_depth_noise_grows_with_distance_drops_edges_and_repeats_by_seed():
    ideal = np.zeros((200, 200), dtype=np.float32)
    ideal[:, :100] = 0.5
    ideal[:, 100:180] = 1.5  # columns 180+ see nothing
    noise = cam.DepthNoise()
    noisy = noise.apply(ideal, np.random.default_rng(0))
    assert np.array_equal(noisy, noise.apply(ideal, np.random.default_rng(0)))
    assert not np.array_equal(noisy, noise.apply(ideal, np.random.default_rng(1)))
    assert noisy.dtype == np.float32 and (noisy >= 0).all()
    assert not noisy[:, 180:].any()
    near, far = noisy[:, 10:90], noisy[:, 110:170]
    near_std, far_std = near[near > 0].std(), far[far > 0].std()
    assert near_std == pytest.approx(noise.axial_sigma_m(np.float64(0.5)), rel=0.25)
    assert far_std > 1.5 * near_std
    assert np.allclose(noisy * 1000, np.round(noisy * 1000), atol=1e-3)  # 1 mm depth unit
    edge_dropout = (noisy[:, 99] == 0).mean()  # nearer side of the 0.5 / 1.5 m step
    assert edge_dropout > 0.3 and (noisy[:, 50] == 0).mean() < 0.05
    close = noise.apply(np.full((10, 10), 0.05, np.float32), np.random.default_rng(0))
    assert not close.any()  # inside the sensor's minimum range


def test_noisy_observation_is_still_valid():
    with direct_client() as client:
        load_table(client)
        T_world_camera = cam.look_at([-0.3, 0.0, 0.4], [0.0, 0.0, 0.0])
        observation = cam.render_observation(
            client, T_world_camera, SMALL, depth_noise=cam.DepthNoise(), noise_seed=3
        )
    assert isinstance(observation, Observation) and (observation.depth_m > 0).mean() > 0.5
