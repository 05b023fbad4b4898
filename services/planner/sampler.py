"""Normal-based grasp initialisation (paper Sec. III-D, "Normal-based Grasp Initialization").

For each sample: pick a cloud point p with outward normal n; the palm's x-axis (palm normal,
toward the object) is -n; its y-axis (little finger -> thumb) is the longest side of the
object's principal-axes bounding box, made orthogonal to x (the other side when the longest
one is nearly parallel to x), with a random sign; z = x cross y (along the fingers). Then
the palm is placed so that the primitive's grasp centre (`GRASP_CENTRE_PALM_M`, the point in
the palm frame that the fingers close around) sits half the object's local thickness
behind p, and translational and rotational noise are added. Two rules for the lumbrical
(docs/experiments/2026-12-19-edge-on-lumbrical.md): the palm turns about its y-axis so
that -n runs along the jaw's opening, which rises toward the fingers with the open thumb
(`APPROACH_TILT_RAD`), and it only targets points whose normal is not along the object's
thinnest side (`SamplerConfig.edge_on_primitives`), so that the jaw spans that side.
Single-view normals do not say which side of a surface is outside, so a fraction of the
samples approach from the other side (`back_side_fraction`). The command starts near the
primitive's open pre-shape (c ~ U(0, `max_initial_command`), joints from the primitive's
mapping, so within limits).

With `table_z` given, a sample whose pre-shape hand surface reaches below the table top
(plus `table_clearance_m`) is rejected and drawn again.

The sampler alone is the paper's "grasp sampler" baseline (`lensdff.planner.grasp.sample_only`);
it also gives the optimiser its initial grasps.

Frames: everything in the cloud's frame (called world here); the world z is up only for
the table check. Palm frame conventions as in `lensdff.shared.hand` (x toward the object,
y little -> thumb, z along the fingers).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import cast

import numpy as np
import torch
from lensdff.shared.errors import BadRequestError
from lensdff.shared.hand.model import hand_model
from lensdff.shared.hand.primitives import joints_from_command_np, primitive_mapping
from lensdff.shared.messages import PRIMITIVES, Primitive
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

logger = logging.getLogger(__name__)

# Where the object's local centre should sit in the palm frame (metres) for each primitive,
# read off the hand's forward kinematics (`docs/primitives.md`): the cylindrical entry is
# the known-good can wrap (can axis 36 mm in front of the palm, 55 mm along the fingers);
# pinch and tripod put it where the closed fingertips meet; hook inside the closed curl of
# the four fingers above the palm plate; lumbrical between the flat fingers and the thumb.
GRASP_CENTRE_PALM_M: dict[str, tuple[float, float, float]] = {
    "hook": (0.030, 0.000, 0.085),
    "cylindrical": (0.036, 0.000, 0.055),
    "pinch": (0.061, 0.037, 0.122),
    "tripod": (0.072, 0.023, 0.112),
    "lumbrical": (0.080, 0.010, 0.095),
}
# Where the approach (-normal) points in the palm frame, as a turn about the palm y-axis
# (0: along the palm x-axis). The lumbrical's jaw opens along the rising thumb, about 20
# degrees up from the palm x-axis toward the fingers
# (docs/experiments/2026-12-19-edge-on-lumbrical.md).
APPROACH_TILT_RAD: dict[str, float] = {"lumbrical": float(np.deg2rad(20.0))}
if set(GRASP_CENTRE_PALM_M) != set(PRIMITIVES):
    raise RuntimeError("GRASP_CENTRE_PALM_M must cover every primitive")


@dataclass(frozen=True)
class SamplerConfig:
    """Tunables of the normal-based sampler (lengths in metres, angles in radians)."""

    translation_noise_m: float = 0.01  # std of the isotropic position noise
    rotation_noise_rad: float = 0.15  # std of each rotation-vector component
    back_side_fraction: float = 0.5  # share of samples approaching from the other side
    max_initial_command: float = 0.2  # c ~ U(0, this) per command: near the pre-shape
    palm_gap_m: float = 0.003  # the palm face stays at least this far in front of p
    thickness_radius_m: float = 0.02  # lateral radius of the line used for thickness
    min_half_thickness_m: float = 0.005
    max_half_thickness_m: float = 0.04
    min_side_alignment: float = 0.3  # |longest side . y| needed, else use the next side
    normal_radius_m: float = 0.015  # open3d normal estimation: search radius
    normal_max_neighbours: int = 30
    # Fewer object points than this are no surface to grasp (normals, sides and thickness
    # come from point neighbourhoods): 20 points of the 3 mm voxel cloud cover about 2 cm2,
    # the seen side of a 1 cm object.
    min_points: int = 20
    table_clearance_m: float = 0.005  # pre-shape hand points must stay this far above
    max_draw_rounds: int = 20  # rejection rounds for the table check
    hand_points: int = 512  # surface points used for the table check
    # Primitives whose jaw closes along the palm z-axis (fingers above, thumb below):
    # approached only at points whose normal is at most this |cos| from the object's
    # thinnest side, so the thin side lies along z
    # (docs/experiments/2026-12-19-edge-on-lumbrical.md).
    edge_on_primitives: tuple[str, ...] = ("lumbrical",)
    edge_on_max_thin_alignment: float = 0.5


@dataclass(frozen=True)
class SampledGrasps:
    """n initial grasps in the cloud's (world) frame."""

    primitive: str
    T_world_palm: np.ndarray  # (n, 4, 4) float64, palm grasp frame in world
    joints: np.ndarray  # (n, 15) float64 rad, the sampled (near pre-shape) joints
    command: np.ndarray  # (n, k) float64 in [0, 1], the primitive command of `joints`
    surface_point: np.ndarray  # (n, 3) float64 world, the cloud point each grasp targets
    # (n, 3) float64 unit, the line of approach before noise (-normal): the palm x, turned
    # by the primitive's APPROACH_TILT_RAD about the palm y
    approach_world: np.ndarray
    back_side: np.ndarray  # (n,) bool, approached from the far side of the surface

    def __len__(self) -> int:
        return int(self.T_world_palm.shape[0])


# ---- input checks -----------------------------------------------------------------------
def check_cloud(points: np.ndarray, name: str = "points") -> np.ndarray:
    """(N, 3) finite, N >= 1 -> float64 copy; BadRequestError naming what is wrong."""
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise BadRequestError(f"{name} must have shape (N, 3), got {array.shape}")
    if len(array) == 0:
        raise BadRequestError(f"{name} is empty: the cloud needs at least one point")
    if not np.all(np.isfinite(array)):
        raise BadRequestError(f"{name} contains NaN or infinite values")
    return array


def check_primitive(primitive: str) -> Primitive:
    """The primitive's name, or BadRequestError listing the valid ones."""
    try:
        primitive_mapping(primitive)
    except ValueError as error:
        raise BadRequestError(str(error)) from None
    return cast(Primitive, primitive)


# ---- geometry ---------------------------------------------------------------------------
def estimate_normals(
    points_world: np.ndarray,
    config: SamplerConfig = SamplerConfig(),
    viewpoint_world: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 3) points -> (N, 3) float64 unit normals by open3d (hybrid radius/kNN search),
    oriented toward `viewpoint_world` (3,) when given, else away from the cloud's centroid."""
    import open3d  # imported here: it takes a while to import and only this needs it

    points_world = check_cloud(points_world)
    cloud = open3d.geometry.PointCloud(open3d.utility.Vector3dVector(points_world))
    cloud.estimate_normals(
        open3d.geometry.KDTreeSearchParamHybrid(
            radius=config.normal_radius_m, max_nn=config.normal_max_neighbours
        )
    )
    normals = np.asarray(cloud.normals, dtype=np.float64).copy()
    if len(normals) != len(points_world) or not np.all(np.isfinite(normals)):
        normals = np.zeros_like(points_world)
    reference = points_world.mean(axis=0) if viewpoint_world is None else viewpoint_world
    outward = points_world - reference if viewpoint_world is None else reference - points_world
    flip = np.sum(normals * outward, axis=1) < 0.0
    normals[flip] *= -1.0
    missing = np.linalg.norm(normals, axis=1) < 0.5  # open3d gives 0 for isolated points
    if np.any(missing):
        fallback = outward[missing]
        norm = np.linalg.norm(fallback, axis=1, keepdims=True)
        normals[missing] = np.where(norm > 1e-9, fallback / np.maximum(norm, 1e-9), [0, 0, 1])
    return normals


def principal_sides(points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's principal-axes bounding box: axes (3, 3) as rows, longest side first,
    and the side lengths (3,) metres."""
    centred = points_world - points_world.mean(axis=0)
    if len(points_world) < 3:
        return np.eye(3), np.zeros(3)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    if axes.shape[0] < 3:
        axes = np.vstack([axes, np.cross(axes[0], axes[1])[None]])
    lengths = np.ptp(centred @ axes.T, axis=0)
    order = np.argsort(-lengths, kind="stable")
    return axes[order], lengths[order]


def _palm_rotations(
    approach: np.ndarray, sides: np.ndarray, signs: np.ndarray, min_alignment: float
) -> np.ndarray:
    """approach (n, 3) unit palm x, sides (3, 3) box axes longest first, signs (n,) +-1
    -> R_world_palm (n, 3, 3) with y along the longest side that is not along x."""
    rotations = np.empty((len(approach), 3, 3))
    for i, x in enumerate(approach):
        y = None
        for side in sides:
            candidate = side - np.dot(side, x) * x
            if np.linalg.norm(candidate) >= min_alignment:
                y = candidate
                break
        if y is None:  # degenerate box: any direction orthogonal to x
            helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            y = helper - np.dot(helper, x) * x
        y = signs[i] * y / np.linalg.norm(y)
        rotations[i] = np.stack([x, y, np.cross(x, y)], axis=1)
    return rotations


def _half_thickness(
    tree: cKDTree,
    points_world: np.ndarray,
    point: np.ndarray,
    inward: np.ndarray,
    config: SamplerConfig,
) -> float:
    """Half the cloud's depth behind `point` along `inward` (3,) unit, over the points
    within `thickness_radius_m` of that line; clipped to the configured range."""
    reach = config.max_half_thickness_m * 2.0
    near = tree.query_ball_point(point + inward * reach / 2.0, r=reach / 2.0 + 1e-6)
    depth = 0.0
    if near:
        offsets = points_world[near] - point
        along = offsets @ inward
        lateral = np.linalg.norm(offsets - along[:, None] * inward, axis=1)
        inside = along[lateral <= config.thickness_radius_m]
        depth = float(inside.max()) if inside.size else 0.0
    return float(np.clip(depth / 2.0, config.min_half_thickness_m, config.max_half_thickness_m))


def _random_rotations(count: int, sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    """(count, 3, 3) rotations with rotation vectors ~ N(0, sigma^2 I)."""
    return Rotation.from_rotvec(rng.normal(0.0, sigma_rad, (count, 3))).as_matrix()


def hand_min_height(
    T_world_palm: np.ndarray, joints: np.ndarray, num_points: int = 512
) -> np.ndarray:
    """T_world_palm (n, 4, 4), joints (n, 15) -> (n,) lowest world z of the hand surface."""
    model = hand_model(num_points, 0, torch.float64)
    with torch.no_grad():
        points = model.surface_points_world(
            torch.as_tensor(joints, dtype=torch.float64),
            torch.as_tensor(T_world_palm, dtype=torch.float64),
        )
    return points[..., 2].min(dim=1).values.numpy()


def _draw_points(
    normals_world: np.ndarray,
    sides: np.ndarray,
    primitive: str,
    count: int,
    rng: np.random.Generator,
    config: SamplerConfig,
) -> np.ndarray:
    """(count,) indices of the cloud points to approach. For an edge-on primitive, only
    points whose normal is not along the thinnest side `sides[2]` (all points when none
    qualifies): the jaw then spans the thin side instead of the object's width."""
    if primitive in config.edge_on_primitives:
        allowed = np.flatnonzero(
            np.abs(normals_world @ sides[2]) <= config.edge_on_max_thin_alignment
        )
        if len(allowed):
            return allowed[rng.integers(len(allowed), size=count)]
    return rng.integers(len(normals_world), size=count)


def _draw(
    points_world: np.ndarray,
    normals_world: np.ndarray,
    tree: cKDTree,
    sides: np.ndarray,
    primitive: str,
    count: int,
    rng: np.random.Generator,
    config: SamplerConfig,
) -> SampledGrasps:
    mapping = primitive_mapping(primitive)
    index = _draw_points(normals_world, sides, primitive, count, rng, config)
    back = rng.random(count) < config.back_side_fraction
    outward = normals_world[index] * np.where(back, -1.0, 1.0)[:, None]
    approach = -outward
    signs = np.where(rng.random(count) < 0.5, -1.0, 1.0)
    tilt = APPROACH_TILT_RAD.get(primitive, 0.0)
    turn = Rotation.from_rotvec([0.0, tilt, 0.0]).as_matrix()
    approach_palm = turn[0]  # the approach direction in the palm frame, (cos t, 0, sin t)
    rotations = _palm_rotations(approach, sides, signs, config.min_side_alignment) @ turn
    centre_palm = np.asarray(GRASP_CENTRE_PALM_M[primitive])
    translations = np.empty((count, 3))
    for i in range(count):
        point = points_world[index[i]]
        half = _half_thickness(tree, points_world, point, approach[i], config)
        # The surface point sits `half` in front of the grasp centre along the approach,
        # but never closer than the palm gap to (or behind) the palm face.
        offset = centre_palm - half * approach_palm
        offset[0] = max(offset[0], config.palm_gap_m)
        translations[i] = point - rotations[i] @ offset
    # Noise: rotation about the targeted surface point's line of approach is what matters,
    # so rotate about the palm origin after placing it, then shift.
    noise = _random_rotations(count, config.rotation_noise_rad, rng)
    T_world_palm = np.tile(np.eye(4), (count, 1, 1))
    T_world_palm[:, :3, :3] = noise @ rotations
    T_world_palm[:, :3, 3] = translations + rng.normal(0.0, config.translation_noise_m, (count, 3))
    command = rng.uniform(0.0, config.max_initial_command, (count, mapping.command_dim))
    return SampledGrasps(
        primitive=primitive,
        T_world_palm=T_world_palm,
        joints=joints_from_command_np(primitive, command),
        command=command,
        surface_point=points_world[index].copy(),
        approach_world=approach,
        back_side=back,
    )


def _concat(parts: list[SampledGrasps], keep: np.ndarray) -> SampledGrasps:
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(part, name) for part in parts])[keep]

    return SampledGrasps(
        primitive=parts[0].primitive,
        T_world_palm=cat("T_world_palm"),
        joints=cat("joints"),
        command=cat("command"),
        surface_point=cat("surface_point"),
        approach_world=cat("approach_world"),
        back_side=cat("back_side"),
    )


def sample_grasps(
    points_world: np.ndarray,
    normals_world: np.ndarray | None,
    primitive: str,
    n: int,
    rng: np.random.Generator | int | None = None,
    config: SamplerConfig = SamplerConfig(),
    table_z: float | None = None,
    viewpoint_world: np.ndarray | None = None,
) -> SampledGrasps:
    """n normal-based initial grasps on an object cloud (see the module docstring).

    points_world: (N, 3) the object's cloud; normals_world: (N, 3) outward unit normals, or
    None to estimate them with open3d (oriented toward `viewpoint_world` (3,) if given, else
    away from the centroid); rng: a Generator or a seed; table_z: the table top's world z,
    if any (world z up), to reject grasps whose pre-shape goes through the table.

    BadRequestError for a malformed cloud, mismatched normals, an unknown primitive or
    n < 1. When the table check rejects too many draws, the least-violating draws fill
    the remainder (logged).
    """
    points_world = check_cloud(points_world)
    if len(points_world) < config.min_points:
        raise BadRequestError(
            f"the object cloud has {len(points_world)} points; grasping needs at least "
            f"{config.min_points} (a surface to estimate normals and sides on): give more of "
            "the object, or a smaller voxel size"
        )
    check_primitive(primitive)
    if n < 1:
        raise BadRequestError(f"the number of grasps n must be at least 1, got {n}")
    if normals_world is None:
        normals_world = estimate_normals(points_world, config, viewpoint_world)
    else:
        normals_world = check_cloud(normals_world, "normals")
        if normals_world.shape != points_world.shape:
            raise BadRequestError(
                f"normals have shape {normals_world.shape} but points {points_world.shape}"
            )
        norm = np.linalg.norm(normals_world, axis=1, keepdims=True)
        if np.any(norm < 1e-9):
            raise BadRequestError("normals contains zero-length vectors")
        normals_world = normals_world / norm
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    tree = cKDTree(points_world)
    sides, _ = principal_sides(points_world)

    if table_z is None:
        return _draw(points_world, normals_world, tree, sides, primitive, n, rng, config)
    parts: list[SampledGrasps] = []
    heights: list[np.ndarray] = []
    floor = float(table_z) + config.table_clearance_m
    for _ in range(config.max_draw_rounds):
        part = _draw(points_world, normals_world, tree, sides, primitive, n, rng, config)
        parts.append(part)
        heights.append(hand_min_height(part.T_world_palm, part.joints, config.hand_points))
        if int(np.sum(np.concatenate(heights) >= floor)) >= n:
            break
    height = np.concatenate(heights)
    valid = np.flatnonzero(height >= floor)
    if len(valid) < n:
        logger.warning(
            "only %d of %d draws clear the table at z=%.3f; filling with the least-violating",
            len(valid),
            len(height),
            table_z,
        )
        rest = np.argsort(-height, kind="stable")
        rest = rest[~np.isin(rest, valid)]
        valid = np.concatenate([valid, rest[: n - len(valid)]])
    return _concat(parts, valid[:n])
