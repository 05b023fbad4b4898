"""The class-agnostic geometric segmenter: candidate objects of an RGB-D view, from depth alone.

No prompt plays a part here (docs/method.md, the segmentation steps). A *segmenter*
(chosen by name from `SEGMENTERS`, default "geometric") proposes candidate objects of a view,
each a pixel mask with its world points. The geometric default: back-project
(`backproject`), drop flying pixels at occluding edges (`flying_pixels`), remove the table
(`fit_table_plane`: RANSAC plane, least-squares refit; `above_table`), cluster what stands
on it (`cluster_labels`: DBSCAN on voxel centroids), map the clusters back to
full-resolution pixel masks and refine them (`cluster_masks`). A SAM-family segmenter can
be registered beside it (`register_segmenter`) without touching any caller. The junction
join's geometric tests (`masks_touch`, `points_near`) live here too; which pieces join the
winner is the selection's rule (`lensdff.perception.select.merge_parts`).

Frames and shapes (see `lensdff.shared.sim.camera` for the camera convention):
- camera frame: OpenCV (x right, y down, z forward, metres); `T_world_camera: (4, 4)`
  maps camera points to world points; `K: (3, 3)` pinhole intrinsics in pixels.
- `depth_m: (H, W) float32`, metres along the optical axis; 0, NaN or inf = no return.
- `rgb: (H, W, 3) uint8`; pixel `uv` = (column, row) integers, int32.
- `bbox_xyxy = (x0, y0, x1, y1)`: pixel columns [x0, x1) and rows [y0, y1).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import open3d as o3d
from lensdff.perception.backend import normalize
from lensdff.perception.tunables import DEFAULT_CONFIG, SegmentConfig
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.geometry import backproject, voxel_indices
from lensdff.shared.messages import check_rigid
from scipy import ndimage
from scipy.spatial import cKDTree

BBox = tuple[int, int, int, int]  # (x0, y0, x1, y1), x1 and y1 exclusive


@dataclass(frozen=True)
class RGBDView:
    """One validated view: `rgb (H, W, 3) uint8`, `depth_m (H, W) float32` (0 = no return,
    NaN/inf already replaced by 0), `K (3, 3) float64`, `T_world_camera (4, 4) float64`."""

    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.depth_m.shape[0]), int(self.depth_m.shape[1]))

    @property
    def camera_position_world(self) -> np.ndarray:
        """(3,) float64, the camera centre in the world frame."""
        return self.T_world_camera[:3, 3]


@dataclass(frozen=True)
class Candidate:
    """One object a segmenter proposes.

    `mask (H, W) bool` is the refined pixel mask; `uv (M, 2) int32` the mask's pixels that
    have a 3D point, and `points_world (M, 3) float32` those points, row for row.
    """

    mask: np.ndarray
    bbox_xyxy: BBox
    uv: np.ndarray
    points_world: np.ndarray


# ---- validation -------------------------------------------------------------------------
def validate_view(
    rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray
) -> RGBDView:
    """Check one view's arrays; raise `BadRequestError` naming what is wrong."""
    rgb = np.asarray(rgb)
    depth = np.asarray(depth_m)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise BadRequestError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise BadRequestError(f"depth_m must be (H, W) float, got {depth.shape} {depth.dtype}")
    if depth.size == 0:
        raise BadRequestError(f"depth_m is empty ({depth.shape})")
    if depth.shape != rgb.shape[:2]:
        raise BadRequestError(f"depth_m has shape {depth.shape} but rgb is {rgb.shape[:2]}")
    depth = depth.astype(np.float32, copy=True)
    depth[~np.isfinite(depth)] = 0.0  # NaN / inf: no return
    if (depth < 0).any():
        raise BadRequestError("depth_m has negative values; use 0 (or NaN) for no return")
    if not (depth > 0).any():
        raise BadRequestError("depth_m has no valid pixel (all zero, NaN or inf)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise BadRequestError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    if (
        K[0, 0] <= 0
        or K[1, 1] <= 0
        or not np.allclose(K[2], [0.0, 0.0, 1.0])
        or abs(K[0, 1]) > 1e-9
        or abs(K[1, 0]) > 1e-9
    ):
        raise BadRequestError(
            "K must be a pinhole intrinsic matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
            f"with fx, fy > 0, got {K.tolist()}"
        )
    T = np.asarray(T_world_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise BadRequestError(f"T_world_camera must be a finite (4, 4) matrix, got shape {T.shape}")
    try:
        check_rigid(T, "T_world_camera")
    except ValueError as error:
        raise BadRequestError(str(error)) from error
    return RGBDView(rgb=rgb, depth_m=depth, K=K, T_world_camera=T)


@contextmanager
def timed(timings_s: dict[str, float], stage: str) -> Iterator[None]:
    """Add the seconds the block takes to `timings_s[stage]`."""
    start = time.perf_counter()
    try:
        yield
    finally:
        timings_s[stage] = timings_s.get(stage, 0.0) + time.perf_counter() - start


# ---- geometry ---------------------------------------------------------------------------
def flying_pixels(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """`(H, W) bool`: valid pixels whose depth is more than `jump_m` from both neighbours
    along a row or a column (both valid) -- the mixed pixels a sensor returns at occluding
    edges, which float between the object and the background in 3D."""
    depth = np.asarray(depth_m, dtype=np.float32)
    flying = np.zeros(depth.shape, dtype=bool)
    centre = depth[1:-1, 1:-1]
    valid = centre > 0
    for before, after in (
        (depth[1:-1, :-2], depth[1:-1, 2:]),  # left, right
        (depth[:-2, 1:-1], depth[2:, 1:-1]),  # up, down
    ):
        isolated = (
            (before > 0)
            & (after > 0)
            & (np.abs(centre - before) > jump_m)
            & (np.abs(centre - after) > jump_m)
        )
        flying[1:-1, 1:-1] |= valid & isolated
    return flying


def voxel_mean(values: np.ndarray, inverse: np.ndarray, n_voxels: int) -> np.ndarray:
    """Mean of `values (N, C)` per voxel -> `(V, C)` float32 (`inverse` from `voxel_indices`)."""
    order = np.argsort(inverse, kind="stable")
    counts = np.bincount(inverse, minlength=n_voxels)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    sums = np.add.reduceat(np.asarray(values, dtype=np.float32)[order], starts, axis=0)
    return (sums / counts[:, None]).astype(np.float32)


@dataclass(frozen=True)
class Plane:
    """`normal · p + offset = 0` in the world frame; `normal (3,)` unit, toward the camera.

    `residual_m` is the robust spread (1.4826 x median absolute distance) of its inliers.
    """

    normal: np.ndarray
    offset: float
    residual_m: float

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 metres, positive on the camera's side."""
        n = self.normal.astype(np.float32)
        distance = points[:, 0] * n[0]  # element-wise: see `backproject` on BLAS
        distance += points[:, 1] * n[1]
        distance += points[:, 2] * n[2]
        distance += np.float32(self.offset)
        return distance


def ransac_plane(
    points: np.ndarray, distance_m: float, iterations: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The plane through three of `points` (P, 3) that has the most points within
    `distance_m`, of `iterations` random triples: (normal (3,) unit, offset), flattened to
    (4,), and the inliers' indices. The first best triple wins a tie, so the same points
    and `rng` always give the same plane (open3d's multithreaded `segment_plane` does not,
    whatever its seed: its inliers varied between calls on one view)."""
    triples = rng.integers(len(points), size=(iterations, 3))
    a, b, c = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    normals = np.cross(b - a, c - a)  # (I, 3)
    length = np.linalg.norm(normals, axis=1)
    degenerate = length < 1e-12  # a repeated or collinear triple: no plane
    normals = normals / np.where(degenerate, 1.0, length)[:, None]
    offsets = -np.einsum("ij,ij->i", normals, a)
    support = (np.abs(points @ normals.T + offsets) <= distance_m).sum(axis=0)  # (I,)
    support[degenerate] = -1
    best = int(np.argmax(support))
    inliers = np.flatnonzero(np.abs(points @ normals[best] + offsets[best]) <= distance_m)
    return np.append(normals[best], offsets[best]), inliers


def fit_table_plane(
    points_world: np.ndarray, camera_position_world: np.ndarray, config: SegmentConfig
) -> Plane:
    """The dominant plane of a view (RANSAC on a thinned cloud, least-squares refit).

    Raises `NotFoundError` when no plane holds `plane_min_inlier_fraction` of the thinned
    cloud: without a table there is nothing to segment objects from.
    """
    thinned = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(points_world[:: config.plane_subsample].astype(np.float64))
    ).voxel_down_sample(config.plane_voxel_m)
    n_thinned = len(thinned.points)
    if n_thinned < 3:
        raise NotFoundError(f"the view has too few depth points ({len(points_world)}) for a table")
    thinned_points = np.asarray(thinned.points)
    model, inliers = ransac_plane(
        thinned_points,
        config.plane_distance_m,
        config.plane_iterations,
        np.random.default_rng(config.random_seed),
    )
    if len(inliers) < config.plane_min_inlier_fraction * n_thinned:
        raise NotFoundError(
            f"no table plane in the view: the best plane holds {len(inliers)} of "
            f"{n_thinned} points",
            details={"best_score": None, "scores": []},
        )
    inlier_points = thinned_points[inliers]
    centroid = inlier_points.mean(axis=0)
    normal = np.linalg.svd(inlier_points - centroid, full_matrices=False)[2][2]
    if float(np.dot(normal, model[:3])) < 0:
        normal = -normal
    offset = -float(normal @ centroid)
    if float(normal @ camera_position_world) + offset < 0:
        normal, offset = -normal, -offset
    residual_m = 1.4826 * float(np.median(np.abs(inlier_points @ normal + offset)))
    return Plane(normal=normal, offset=offset, residual_m=residual_m)


def fill_small_holes(mask: np.ndarray, fillable: np.ndarray, max_hole_px: int) -> np.ndarray:
    """`mask` with enclosed holes of at most `max_hole_px` pixels filled, where every
    hole pixel is `fillable` (no depth, flying, or above the table but unclustered)."""
    holes, n_holes = ndimage.label(~mask)
    if n_holes == 0:
        return mask
    sizes = np.bincount(holes.ravel(), minlength=n_holes + 1)
    not_fillable = np.bincount(holes.ravel(), weights=~fillable.ravel(), minlength=n_holes + 1)
    border = np.unique(
        np.concatenate([holes[0], holes[-1], holes[:, 0], holes[:, -1]])
    )  # components touching the crop's edge are outside, not holes
    fill = (sizes <= max_hole_px) & (not_fillable == 0)
    fill[0] = False
    fill[border] = False
    return mask | fill[holes]


# ---- segmenters -------------------------------------------------------------------------
@runtime_checkable
class Segmenter(Protocol):
    """Proposes candidate objects of one view; the prompt plays no part here."""

    name: str

    def candidates(self, view: RGBDView, timings_s: dict[str, float]) -> list[Candidate]:
        """Candidates of `view` (possibly none), adding seconds per stage to `timings_s`."""
        ...


class GeometricSegmenter:
    """Objects standing on the table, from depth alone (see the module docstring)."""

    name = "geometric"

    def __init__(self, config: SegmentConfig = DEFAULT_CONFIG) -> None:
        self.config = config

    def candidates(self, view: RGBDView, timings_s: dict[str, float]) -> list[Candidate]:
        config = self.config
        with timed(timings_s, "backproject"):
            points_world, flat = view_points(view)
        with timed(timings_s, "flying"):
            flying = flying_pixels(view.depth_m, config.flying_jump_m).ravel()
            keep = ~flying[flat]
        with timed(timings_s, "plane"):
            above = above_table(points_world, keep, view.camera_position_world, config)
        with timed(timings_s, "cluster"):
            object_index = np.flatnonzero(above)  # rows of points_world above the table
            if len(object_index) == 0:
                return []
            labels = cluster_labels(points_world[object_index], config)
        with timed(timings_s, "masks"):
            return cluster_masks(
                view, points_world, flat, object_index, labels, flying, above, config
            )


def view_points(view: RGBDView) -> tuple[np.ndarray, np.ndarray]:
    """The view back-projected: `points_world (N, 3) float32` and `flat (N,) int64`, the
    pixel of each (row * W + column)."""
    points_world, uv = backproject(view.depth_m, view.K, view.T_world_camera)
    return points_world, uv[:, 1].astype(np.int64) * view.shape[1] + uv[:, 0]


def above_table(
    points_world: np.ndarray,
    keep: np.ndarray,
    camera_position_world: np.ndarray,
    config: SegmentConfig = DEFAULT_CONFIG,
) -> np.ndarray:
    """`(N,) bool`: the kept points of `points_world (N, 3)` that stand on the table (above
    its noise band, below `max_height_m`): table removal. `NotFoundError` without a table."""
    plane = fit_table_plane(points_world, camera_position_world, config)
    height_m = plane.signed_distance(points_world)
    min_height_m = max(config.above_plane_min_m, config.above_plane_sigmas * plane.residual_m)
    return keep & (height_m > min_height_m) & (height_m < config.max_height_m)


def cluster_labels(points_world: np.ndarray, config: SegmentConfig = DEFAULT_CONFIG) -> np.ndarray:
    """`(M,) int64` cluster of each of `points_world (M, 3)` (-1 = noise): DBSCAN on the
    centroids of `cluster_voxel_m` voxels, each point taking its voxel's label."""
    inverse, first = voxel_indices(points_world, config.cluster_voxel_m)
    centroids = voxel_mean(points_world, inverse, len(first))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centroids.astype(np.float64)))
    voxel_labels = np.asarray(
        cloud.cluster_dbscan(config.dbscan_eps_m, config.dbscan_min_points), dtype=np.int64
    )
    return voxel_labels[inverse]


def cluster_masks(
    view: RGBDView,
    points_world: np.ndarray,
    flat: np.ndarray,
    object_index: np.ndarray,
    labels: np.ndarray,
    flying: np.ndarray,
    above: np.ndarray,
    config: SegmentConfig = DEFAULT_CONFIG,
) -> list[Candidate]:
    """Full-resolution masks of the clusters, small holes filled, specks dropped.

    `points_world (N, 3) float32` are the view's points and `flat (N,) int64` their pixels
    (row * W + column); `object_index (M,)` the rows above the table and `labels (M,)`
    their clusters (-1 = noise); `flying (H * W,) bool` and `above (N,) bool` as computed
    by `flying_pixels` and `above_table`.
    """
    height, width = view.shape
    n_pixels = height * width
    label_flat = np.full(n_pixels, -1, dtype=np.int32)
    label_flat[flat[object_index]] = labels
    label_image = label_flat.reshape(height, width)
    # Fillable hole pixels: no depth, flying, or above the table but unclustered.
    on_table = np.zeros(n_pixels, dtype=bool)
    on_table[flat[~above & ~flying[flat]]] = True
    fillable = ~on_table.reshape(height, width)
    point_row_flat = np.full(n_pixels, -1, dtype=np.int64)
    point_row_flat[flat[object_index]] = object_index
    point_row = point_row_flat.reshape(height, width)

    candidates: list[Candidate] = []
    slices = ndimage.find_objects(label_image + 1)  # slices[k]: cluster label k
    for label, box in enumerate(slices):
        if box is None:
            continue
        rows, cols = box
        y0, y1 = max(rows.start - 1, 0), min(rows.stop + 1, height)
        x0, x1 = max(cols.start - 1, 0), min(cols.stop + 1, width)
        crop = label_image[y0:y1, x0:x1] == label
        if int(crop.sum()) < config.min_cluster_pixels:
            continue
        members = object_index[labels == label]
        extent = points_world[members].max(axis=0) - points_world[members].min(axis=0)
        if float(extent.max()) > config.max_cluster_extent_m:
            continue
        crop = fill_small_holes(crop, fillable[y0:y1, x0:x1], config.max_hole_px)
        mask = np.zeros((height, width), dtype=bool)
        mask[y0:y1, x0:x1] = crop
        rows_in_mask = point_row[y0:y1, x0:x1][crop]
        rows_in_mask = rows_in_mask[rows_in_mask >= 0]  # pixels with a point above the table
        vs, us = np.nonzero(crop)
        candidates.append(
            Candidate(
                mask=mask,
                bbox_xyxy=(
                    int(us.min()) + x0,
                    int(vs.min()) + y0,
                    int(us.max()) + x0 + 1,
                    int(vs.max()) + y0 + 1,
                ),
                uv=np.stack(
                    [flat[rows_in_mask] % width, flat[rows_in_mask] // width], axis=1
                ).astype(np.int32),
                points_world=points_world[rows_in_mask],
            )
        )
    return candidates


SegmenterFactory = Callable[[SegmentConfig], Segmenter]
SEGMENTERS: dict[str, SegmenterFactory] = {"geometric": GeometricSegmenter}
DEFAULT_SEGMENTER = "geometric"


def register_segmenter(name: str, factory: SegmenterFactory) -> None:
    """Make a segmenter available by `name` (e.g. a SAM-family model) to `make_segmenter`."""
    if not name:
        raise BadRequestError("a segmenter needs a non-empty name")
    SEGMENTERS[name] = factory


def make_segmenter(
    name: str = DEFAULT_SEGMENTER, config: SegmentConfig = DEFAULT_CONFIG
) -> Segmenter:
    """The segmenter registered as `name`, built with `config`."""
    if name not in SEGMENTERS:
        raise BadRequestError(f"unknown segmenter {name!r}; known: {', '.join(sorted(SEGMENTERS))}")
    return SEGMENTERS[name](config)


# ---- junction join: geometric tests between two candidates ---------------------------------
def masks_touch(a: Candidate, b: Candidate, gap_px: int, structure: np.ndarray) -> bool:
    """Whether `a`'s mask comes within `gap_px` of `b`'s in the image (`structure`: the
    `(2 gap_px + 1, 2 gap_px + 1)` all-true dilation element)."""
    (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = a.bbox_xyxy, b.bbox_xyxy
    x0, y0 = max(ax0, bx0 - gap_px), max(ay0, by0 - gap_px)
    x1, y1 = min(ax1, bx1 + gap_px), min(ay1, by1 + gap_px)
    if x0 >= x1 or y0 >= y1:
        return False  # the boxes are farther apart than the gap
    # b's mask dilated by the gap on the window where a's box meets b's padded box, from a
    # crop padded by the gap so that the dilation sees every pixel it needs.
    py0, px0 = max(y0 - gap_px, 0), max(x0 - gap_px, 0)
    padded = b.mask[py0 : y1 + gap_px, px0 : x1 + gap_px]
    grown = ndimage.binary_dilation(padded, structure)[y0 - py0 : y1 - py0, x0 - px0 : x1 - px0]
    return bool((grown & a.mask[y0:y1, x0:x1]).any())


def points_near(a: Candidate, b: Candidate, gap_m: float) -> bool:
    """Whether some point of `a` comes within `gap_m` of some point of `b` in 3D."""
    pa, pb = a.points_world, b.points_world
    # Only the points of each within the gap of the other's box can be that close.
    pa = pa[np.all((pa >= pb.min(axis=0) - gap_m) & (pa <= pb.max(axis=0) + gap_m), axis=1)]
    if len(pa) == 0:
        return False
    pb = pb[np.all((pb >= pa.min(axis=0) - gap_m) & (pb <= pa.max(axis=0) + gap_m), axis=1)]
    if len(pb) == 0:
        return False
    small, large = (pa, pb) if len(pa) <= len(pb) else (pb, pa)
    distance, _ = cKDTree(small).query(large, k=1, distance_upper_bound=gap_m)
    return bool(np.isfinite(distance).any())


def normals_toward_camera(
    points_world: np.ndarray, camera_position_world: np.ndarray, knn: int
) -> np.ndarray:
    """`(N, 3) float32` unit normals of `points_world (N, 3)` from k nearest neighbours,
    flipped to face `camera_position_world (3,)`."""
    if len(points_world) < 3:
        direction = camera_position_world[None, :] - points_world
        return normalize(direction)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_world.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=knn))
    cloud.orient_normals_towards_camera_location(camera_position_world.astype(np.float64))
    return np.asarray(cloud.normals, dtype=np.float32)
