"""Headless RGB-D rendering (PyBullet TinyRenderer) in the OpenCV camera convention.

Conventions: the camera frame is OpenCV's (x right, y down, z forward, metres);
`T_world_camera: (4, 4)` maps camera points to world points; pixel (u, v) = (column, row)
with (0, 0) the centre of the top-left pixel, so `u = fx x / z + cx`. `depth_m` is the
distance along the optical axis (z), 0 where nothing is seen within the far plane.

PyBullet wants OpenGL matrices (camera looks down -z, y up, clip space in [-1, 1]); the
converters below are the only place that knows about that.

Viewpoints: `demo_views` puts `n` cameras around the target (the paper's sparse demo
views); `test_views` lists the wrist views of the single-view-with-fallback protocol, first
the one a robot on the -x side of the table takes, then the fallbacks in order.

`render_ground_truth_mask` reads the simulator's segmentation. It exists for tests and
metrics only: no pipeline code (perception, distill, planner) may use it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet
from lensdff.shared.messages import Observation, Scene
from lensdff.shared.sim.bullet import object_name_of_body, part_name_of_link
from lensdff.shared.sim.config import CAMERA, DEPTH_NOISE, LIGHTING, TABLE, VIEWS
from lensdff.shared.sim.objects.library import ObjectLibrary, default_library
from lensdff.shared.sim.scene import SceneError, build_world, direct_client, scene_object

log = logging.getLogger(__name__)

# OpenGL camera axes in OpenCV camera axes: x kept, y and z flipped.
T_CV_GL = np.diag([1.0, -1.0, -1.0, 1.0])
LINK_SHIFT = 24  # PyBullet packs (link index + 1) above bit 24 of a segmentation value
# Where TinyRenderer puts the principal point, in pixels, relative to OpenCV's convention.
TINY_RENDERER_OFFSET_U = 0.0
TINY_RENDERER_OFFSET_V = 1.0


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera with an image size and the renderer's clip planes."""

    width: int = CAMERA.width
    height: int = CAMERA.height
    fx: float = CAMERA.fx
    fy: float = CAMERA.fy
    cx: float = CAMERA.cx
    cy: float = CAMERA.cy
    near_m: float = CAMERA.near_m
    far_m: float = CAMERA.far_m

    @classmethod
    def d435(cls, width: int = CAMERA.width, height: int = CAMERA.height) -> CameraIntrinsics:
        """The RealSense D435 colour camera of `CAMERA`, scaled to `width` x `height`."""
        sx, sy = width / CAMERA.width, height / CAMERA.height
        return cls(
            width=width,
            height=height,
            fx=CAMERA.fx * sx,
            fy=CAMERA.fy * sy,
            # pixel centres: continuous coordinate (c + 0.5) scales, not c
            cx=(CAMERA.cx + 0.5) * sx - 0.5,
            cy=(CAMERA.cy + 0.5) * sy - 0.5,
        )

    @classmethod
    def from_K(
        cls,
        K: np.ndarray,
        width: int,
        height: int,
        near_m: float = CAMERA.near_m,
        far_m: float = CAMERA.far_m,
    ) -> CameraIntrinsics:
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], near_m, far_m)

    @property
    def K(self) -> np.ndarray:
        """The (3, 3) float64 intrinsic matrix, pixels."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def min_half_fov_rad(self) -> float:
        """The smaller of the horizontal and vertical half fields of view."""
        return float(
            min(np.arctan(0.5 * self.width / self.fx), np.arctan(0.5 * self.height / self.fy))
        )


# ---- matrix conversions -------------------------------------------------------------------
def projection_matrix_from_K(
    K: np.ndarray, width: int, height: int, near_m: float, far_m: float
) -> tuple[float, ...]:
    """PyBullet's projection matrix (16 floats, column-major) for pinhole intrinsics `K`.

    Maps a camera point to OpenGL clip space so that TinyRenderer draws it at pixel
    `u = fx x / z + cx`, `v = fy y / z + cy` (OpenCV, row 0 on top). The principal-point
    terms carry TinyRenderer's own pixel offsets (its rows are flipped from the window's),
    measured from rendered box edges to within 0.1 px (`tests/sim/test_camera.py`).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 2] = 1.0 - 2.0 * (cx + TINY_RENDERER_OFFSET_U) / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + TINY_RENDERER_OFFSET_V) / height - 1.0
    P[2, 2] = -(far_m + near_m) / (far_m - near_m)
    P[2, 3] = -2.0 * far_m * near_m / (far_m - near_m)
    P[3, 2] = -1.0
    return tuple(P.T.ravel().tolist())


def K_from_projection_matrix(projection: Sequence[float], width: int, height: int) -> np.ndarray:
    """The (3, 3) intrinsics of a PyBullet projection matrix (the inverse of the above)."""
    P = np.asarray(projection, dtype=np.float64).reshape(4, 4).T
    fx = 0.5 * P[0, 0] * width
    fy = 0.5 * P[1, 1] * height
    cx = 0.5 * (1.0 - P[0, 2]) * width - TINY_RENDERER_OFFSET_U
    cy = 0.5 * (P[1, 2] + 1.0) * height - TINY_RENDERER_OFFSET_V
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def view_matrix_from_T_world_camera(T_world_camera: np.ndarray) -> tuple[float, ...]:
    """PyBullet's view matrix (16 floats, column-major) for an OpenCV camera pose."""
    T_gl_world = T_CV_GL @ np.linalg.inv(np.asarray(T_world_camera, dtype=np.float64))
    return tuple(T_gl_world.T.ravel().tolist())


def T_world_camera_from_view_matrix(view: Sequence[float]) -> np.ndarray:
    """The OpenCV `T_world_camera: (4, 4)` of a PyBullet view matrix."""
    T_gl_world = np.asarray(view, dtype=np.float64).reshape(4, 4).T
    return np.linalg.inv(T_CV_GL @ T_gl_world)


def depth_buffer_to_depth_m(depth_buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric depth along the optical axis, `(H, W)` float32; 0 where the buffer hit the far plane.

    TinyRenderer stores OpenGL window depth d in [0, 1]; z = f n / (f - (f - n) d).
    """
    buffer = np.asarray(depth_buffer, dtype=np.float64)
    depth = far_m * near_m / (far_m - (far_m - near_m) * buffer)
    depth[buffer >= 1.0 - 1e-7] = 0.0
    return depth.astype(np.float32)


def look_at(
    eye_world: np.ndarray,
    target_world: np.ndarray,
    up_world: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """`T_world_camera: (4, 4)` of an OpenCV camera at `eye_world` looking at `target_world`.

    Image "up" follows `up_world`; looking straight along it, world +x becomes image up.
    """
    eye = np.asarray(eye_world, dtype=np.float64)
    z_axis = np.asarray(target_world, dtype=np.float64) - eye
    z_axis /= np.linalg.norm(z_axis)
    up = np.asarray(up_world, dtype=np.float64)
    x_axis = np.cross(z_axis, up)
    if np.linalg.norm(x_axis) < 1e-6:
        x_axis = np.cross(z_axis, [1.0, 0.0, 0.0])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x_axis, y_axis, z_axis, eye
    return T


# ---- depth noise --------------------------------------------------------------------------
@dataclass(frozen=True)
class DepthNoise:
    """An optional model of a D435's depth errors; see `DepthNoiseConfig` for the sources.

    Applied in this order: axial Gaussian noise sigma(z) = a + b (z - z0)^2; dropout at
    occluding edges (a 4-neighbour farther by more than `edge_jump_m`, or with no return);
    random dropout; out-of-range returns set to 0; quantisation to `quantisation_m`.
    """

    axial_base_m: float = DEPTH_NOISE.axial_base_m
    axial_quadratic_per_m: float = DEPTH_NOISE.axial_quadratic_per_m
    axial_reference_z_m: float = DEPTH_NOISE.axial_reference_z_m
    edge_jump_m: float = DEPTH_NOISE.edge_jump_m
    edge_dropout_probability: float = DEPTH_NOISE.edge_dropout_probability
    random_dropout_probability: float = DEPTH_NOISE.random_dropout_probability
    min_range_m: float = DEPTH_NOISE.min_range_m
    max_range_m: float = DEPTH_NOISE.max_range_m
    quantisation_m: float = DEPTH_NOISE.quantisation_m

    def axial_sigma_m(self, depth_m: np.ndarray) -> np.ndarray:
        """Standard deviation of the axial noise at each depth (same shape), metres."""
        return (
            self.axial_base_m
            + self.axial_quadratic_per_m * (depth_m - self.axial_reference_z_m) ** 2
        )

    def apply(self, depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A noisy copy of the ideal `depth_m: (H, W)`; float32, 0 where no return."""
        ideal = np.asarray(depth_m, dtype=np.float64)
        valid = ideal > 0
        noisy = ideal + rng.normal(size=ideal.shape) * self.axial_sigma_m(ideal)
        far = np.where(valid, ideal, np.inf)
        padded = np.pad(far, 1, mode="edge")
        neighbours = np.stack(
            [padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]]
        )
        edge = valid & (np.max(neighbours, axis=0) - ideal > self.edge_jump_m)
        drop = edge & (rng.random(ideal.shape) < self.edge_dropout_probability)
        drop |= rng.random(ideal.shape) < self.random_dropout_probability
        keep = valid & ~drop & (noisy >= self.min_range_m) & (noisy <= self.max_range_m)
        if self.quantisation_m > 0:
            noisy = np.round(noisy / self.quantisation_m) * self.quantisation_m
        return np.where(keep, noisy, 0.0).astype(np.float32)


# ---- rendering ----------------------------------------------------------------------------
def _camera_image(
    client_id: int, T_world_camera: np.ndarray, camera: CameraIntrinsics, flags: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    _, _, rgba, depth_buffer, segmentation = pybullet.getCameraImage(
        camera.width,
        camera.height,
        viewMatrix=view_matrix_from_T_world_camera(T_world_camera),
        projectionMatrix=projection_matrix_from_K(
            camera.K, camera.width, camera.height, camera.near_m, camera.far_m
        ),
        lightDirection=list(LIGHTING.direction),
        lightColor=list(LIGHTING.colour),
        lightAmbientCoeff=LIGHTING.ambient,
        lightDiffuseCoeff=LIGHTING.diffuse,
        lightSpecularCoeff=LIGHTING.specular,
        shadow=int(LIGHTING.shadow),
        renderer=pybullet.ER_TINY_RENDERER,
        flags=flags,
        physicsClientId=client_id,
    )
    shape = (camera.height, camera.width)
    return (
        np.asarray(rgba, dtype=np.uint8).reshape(*shape, 4),
        np.asarray(depth_buffer, dtype=np.float32).reshape(shape),
        np.asarray(segmentation, dtype=np.int64).reshape(shape),
    )


def render_observation(
    client_id: int,
    T_world_camera: np.ndarray,
    camera: CameraIntrinsics | None = None,
    *,
    depth_noise: DepthNoise | None = None,
    noise_seed: int = 0,
) -> Observation:
    """An RGB-D `Observation` of whatever client `client_id` holds, from `T_world_camera`.

    Without `depth_noise` the depth is ideal (exact within the far plane). The noise is
    deterministic for `noise_seed`.
    """
    camera = camera or CameraIntrinsics.d435()
    rgba, depth_buffer, _ = _camera_image(
        client_id, T_world_camera, camera, pybullet.ER_NO_SEGMENTATION_MASK
    )
    depth_m = depth_buffer_to_depth_m(depth_buffer, camera.near_m, camera.far_m)
    if depth_noise is not None:
        depth_m = depth_noise.apply(depth_m, np.random.default_rng(noise_seed))
    return Observation(
        rgb=np.ascontiguousarray(rgba[..., :3]),
        depth_m=depth_m,
        K=camera.K,
        T_world_camera=np.asarray(T_world_camera, dtype=np.float64),
    )


@dataclass(frozen=True)
class GroundTruthMask:
    """Which object (and part) each pixel shows, from the simulator. Tests and metrics only.

    `object_index: (H, W) int16` indexes `object_names`, -1 for the table and background;
    `part_index: (H, W) int16` indexes `part_keys` ((object name, part name) pairs), -1
    likewise.
    """

    object_index: np.ndarray
    part_index: np.ndarray
    object_names: tuple[str, ...]
    part_keys: tuple[tuple[str, str], ...]

    def mask(self, object_name: str, part_name: str | None = None) -> np.ndarray:
        """`(H, W)` bool: the pixels of an object, or of one of its parts (empty if unseen)."""
        if part_name is None:
            if object_name not in self.object_names:
                return np.zeros(self.object_index.shape, dtype=bool)
            return self.object_index == self.object_names.index(object_name)
        key = (object_name, part_name)
        if key not in self.part_keys:
            return np.zeros(self.part_index.shape, dtype=bool)
        return self.part_index == self.part_keys.index(key)


def render_ground_truth_mask(
    client_id: int, T_world_camera: np.ndarray, camera: CameraIntrinsics | None = None
) -> GroundTruthMask:
    """The simulator's per-pixel object and part labels for a view.

    FOR TESTS AND METRICS ONLY: no pipeline code may use it (the pipeline must find objects
    from RGB-D and the prompt). Same camera and pose as `render_observation`, so the
    labels line up with its pixels.
    """
    camera = camera or CameraIntrinsics.d435()
    _, _, segmentation = _camera_image(
        client_id,
        T_world_camera,
        camera,
        pybullet.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
    )
    object_index = np.full(segmentation.shape, -1, dtype=np.int16)
    part_index = np.full(segmentation.shape, -1, dtype=np.int16)
    object_names: list[str] = []
    part_keys: list[tuple[str, str]] = []
    for value in np.unique(segmentation):
        if value < 0:
            continue
        body_id = int(value) & ((1 << LINK_SHIFT) - 1)
        link_index = (int(value) >> LINK_SHIFT) - 1
        name = object_name_of_body(body_id, client_id)
        part = part_name_of_link(body_id, link_index, client_id)
        if name is None or name == TABLE.name or part is None:
            continue
        if name not in object_names:
            object_names.append(name)
        if (name, part) not in part_keys:
            part_keys.append((name, part))
        pixels = segmentation == value
        object_index[pixels] = object_names.index(name)
        part_index[pixels] = part_keys.index((name, part))
    return GroundTruthMask(object_index, part_index, tuple(object_names), tuple(part_keys))


# ---- viewpoints ---------------------------------------------------------------------------
def _bounding_sphere(
    scene: Scene, target_name: str | None, library: ObjectLibrary
) -> tuple[np.ndarray, float]:
    """World centre `(3,)` and radius of the target's bounding sphere (or of all objects)."""
    items = (
        [scene_object(scene, target_name, library)] if target_name is not None else scene.objects
    )
    if not items:
        raise SceneError(f"scene {scene.scene_id} has no objects to look at")
    centers, radii = [], []
    for item in items:
        model = library.build(item.category, item.seed)
        center_object = np.append(model.bounds_m.mean(axis=0), 1.0)
        centers.append((item.T_world_object @ center_object)[:3])
        radii.append(model.bounding_radius_m)
    center = np.mean(centers, axis=0)
    radius = max(np.linalg.norm(c - center) + r for c, r in zip(centers, radii, strict=True))
    return center, float(radius)


def orbit_view(
    center_world: np.ndarray, distance_m: float, azimuth_deg: float, elevation_deg: float
) -> np.ndarray:
    """`T_world_camera: (4, 4)` on a sphere around `center_world: (3,)`, looking at it.

    Azimuth in the world xy plane from +x, elevation up from the table, degrees.
    """
    azimuth, elevation = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )
    center = np.asarray(center_world, dtype=np.float64)
    return look_at(center + distance_m * direction, center)


def _fit_distance_m(radius_m: float, camera: CameraIntrinsics, min_distance_m: float) -> float:
    return max(min_distance_m, radius_m / np.tan(VIEWS.fill_fraction * camera.min_half_fov_rad))


def demo_views(
    scene: Scene,
    target_name: str,
    n: int = 4,
    *,
    camera: CameraIntrinsics | None = None,
    library: ObjectLibrary | None = None,
) -> list[np.ndarray]:
    """`n` camera poses `T_world_camera: (4, 4)` evenly around the target, looking at it."""
    if n < 1:
        raise SceneError(f"n must be at least 1, got {n}")
    camera = camera or CameraIntrinsics.d435()
    center, radius = _bounding_sphere(scene, target_name, library or default_library())
    distance = _fit_distance_m(radius, camera, VIEWS.demo_min_distance_m)
    return [
        orbit_view(
            center, distance, VIEWS.demo_first_azimuth_deg + k * 360.0 / n, VIEWS.demo_elevation_deg
        )
        for k in range(n)
    ]


def test_views(
    scene: Scene,
    target_name: str | None = None,
    *,
    camera: CameraIntrinsics | None = None,
    library: ObjectLibrary | None = None,
) -> list[np.ndarray]:
    """The wrist-camera poses of the single-view-with-fallback protocol, in order.

    Each looks at the target (or, without one, at the middle of all objects); the first is
    the view from the robot's side, the rest are taken only when the target was not found.
    """
    camera = camera or CameraIntrinsics.d435()
    center, radius = _bounding_sphere(scene, target_name, library or default_library())
    distance = _fit_distance_m(radius, camera, VIEWS.test_min_distance_m)
    return [
        orbit_view(center, distance, azimuth, elevation)
        for azimuth, elevation in VIEWS.test_views_deg
    ]


test_views.__test__ = False  # type: ignore[attr-defined]  # a view set, not a pytest test


def observe(
    scene: Scene,
    poses: Sequence[np.ndarray],
    camera: CameraIntrinsics | None = None,
    *,
    depth_noise: DepthNoise | None = None,
    noise_seed: int = 0,
    library: ObjectLibrary | None = None,
) -> list[Observation]:
    """Render `scene` from each `T_world_camera` in `poses`, in a private DIRECT client.

    View k's noise uses seed `noise_seed + k`.
    """
    with direct_client() as client_id:
        build_world(scene, client_id, library=library)
        return [
            render_observation(
                client_id, T, camera, depth_noise=depth_noise, noise_seed=noise_seed + k
            )
            for k, T in enumerate(poses)
        ]
