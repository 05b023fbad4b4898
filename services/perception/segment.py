"""Prompted segmentation: which object in an RGB-D view the prompt names, and its 3D points.

Two steps, each replaceable:

1. A *segmenter* (chosen by name from `SEGMENTERS`, default "geometric") proposes candidate
   objects of a view, each a pixel mask with its world points. The geometric default works
   on depth alone: back-project, remove the table (RANSAC plane), cluster what stands on it
   (DBSCAN), map the clusters back to full-resolution pixel masks and refine them. A
   SAM-family segmenter can be registered beside it without touching any caller.
2. `segment` scores every candidate with the vision-language backend: the crop's dense
   features at the candidate's pixels, mask-pooled and unit-normalised, cosine with the
   prompt's text feature. The best candidate above the backend's threshold wins; below it,
   `NotFoundError` carries the best score so the caller can take the next view.

Frames and shapes (see `lensdff.shared.sim.camera` for the camera convention):
- camera frame: OpenCV (x right, y down, z forward, metres); `T_world_camera: (4, 4)`
  maps camera points to world points; `K: (3, 3)` pinhole intrinsics in pixels.
- `depth_m: (H, W) float32`, metres along the optical axis; 0, NaN or inf = no return.
- `rgb: (H, W, 3) uint8`; pixel `uv` = (column, row) integers, int32.
- `bbox_xyxy = (x0, y0, x1, y1)`: pixel columns [x0, x1) and rows [y0, y1).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache
from typing import Protocol, runtime_checkable

import numpy as np
import open3d as o3d
from lensdff.perception.backend import VisionLanguageBackend, normalize
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.geometry import backproject, voxel_indices
from lensdff.shared.messages import check_rigid
from scipy import ndimage
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)

BBox = tuple[int, int, int, int]  # (x0, y0, x1, y1), x1 and y1 exclusive


@dataclass(frozen=True)
class SegmentConfig:
    """Every tunable of prompted segmentation (geometric segmenter + scoring + output).

    Sizes suit table-top objects of 3-25 cm seen from 0.4-1.5 m by a 640x480 camera, with
    depth noise of a few millimetres (`lensdff.shared.sim.camera.DepthNoise`).
    """

    # -- table plane (RANSAC on a thinned copy of the cloud, then a least-squares refit)
    plane_subsample: int = 8  # every k-th valid pixel (raster order) feeds the plane fit
    plane_voxel_m: float = 0.01  # the thinned cloud is voxel-downsampled at this size
    plane_distance_m: float = 0.005  # RANSAC inlier distance
    plane_iterations: int = 150
    plane_min_inlier_fraction: float = 0.2  # of the thinned cloud; less = no table in view
    # Points closer to the table than max(above_plane_min_m, above_plane_sigmas * the
    # table's robust residual) belong to it: thin objects survive ideal depth, noisy depth
    # does not scatter table specks.
    above_plane_min_m: float = 0.002
    above_plane_sigmas: float = 4.0
    max_height_m: float = 0.4  # points higher above the table are not table-top objects
    # -- clustering (DBSCAN on voxel centroids of the points above the table)
    cluster_voxel_m: float = 0.004
    dbscan_eps_m: float = 0.009  # below the 1.5 cm gap scenes keep between objects
    dbscan_min_points: int = 6
    min_cluster_pixels: int = 120  # smaller masks are specks, not objects
    max_cluster_extent_m: float = 0.6  # larger clusters (walls, arms) are not objects
    # -- mask refinement
    flying_jump_m: float = 0.02  # a pixel this far in depth from both neighbours flies
    max_hole_px: int = 150  # enclosed holes up to this area (no table seen) are filled
    # -- scoring
    crop_pad_fraction: float = 0.1  # of the box's larger side, on each side
    crop_pad_min_px: int = 8
    threshold: float = 0.2  # default cosine threshold; each backend should pass its own
    # Parts of one object that clustering split apart (at a depth jump) are merged back: a
    # candidate scoring at least this fraction of the winner's score whose mask comes
    # within `merge_gap_px` of the winner's in the image.
    merge_score_ratio: float = 0.6
    merge_gap_px: int = 3
    # With a category check: a piece joins by its score only if the category it looks
    # most like is the one the prompt names (False: if it agrees `min_agreement` with it).
    merge_same_category: bool = True
    # With a category check: the winner is the best-scoring candidate among those above
    # the threshold whose category agreement is at least this fraction of the best
    # agreement (0: the best score alone). "The handle of the dustpan" scored a drill
    # beside it best in some test views (docs/benchmark.md, "Neighbours merged in").
    select_agreement_ratio: float = 0.25
    # A touching candidate this close to a member in 3D (nearest points) joins whatever it
    # scores: clustering splits a thin junction (a screwdriver's shaft from its handle, 9-13
    # mm apart on the voxel grid), while distinct objects stand at least 15 mm apart
    # (`PLACEMENT.gap_m`; 16.3 mm the least measured between two objects' clusters in the
    # wrist views of test layouts 64-83). 0 turns this off.
    join_gap_m: float = 0.012
    # (the perception service passes `PerceptionConfig.select_threshold`)
    score_max_pixels: int = 1024  # a candidate's score pools at most this many of its pixels
    # -- output cloud
    normal_knn: int = 20
    random_seed: int = 0  # RANSAC sampling, so a view always segments the same way


DEFAULT_CONFIG = SegmentConfig()


def _softmax(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max())
    return shifted / shifted.sum()


@dataclass(frozen=True)
class CategoryCheck:
    """The winner must look like what the prompt names, not like another known category.

    A cosine threshold alone lets a prompt for an absent object pick whatever the view
    holds (the best cluster always resembles some prompt a little). With a closed
    vocabulary (the object library's category names), both sides become a distribution
    over categories: the prompt's `softmax(captions @ prompt / text_temperature)` and
    the winner's `softmax(captions @ pooled / vision_temperature)`; their inner product,
    the chance that both name the same category, must reach `min_agreement`.
    Paraphrases pass because the text model maps them near their category's caption.
    Values measured in `services/perception/config.py`.
    """

    names: tuple[str, ...]  # (R,) category names
    captions: np.ndarray  # (R, D) unit text features of "a {name}"
    text_temperature: float
    vision_temperature: float
    min_agreement: float

    def __post_init__(self) -> None:
        if self.captions.ndim != 2 or len(self.captions) != len(self.names) or not self.names:
            raise ValueError(
                f"captions must be (R, D) with one row per name: {self.captions.shape} "
                f"for {len(self.names)} names"
            )

    def judge(self, prompt: np.ndarray, pooled: np.ndarray) -> tuple[float, str]:
        """(agreement, the category `pooled (D,)` looks most like) for `prompt (D,)`."""
        looks = self.captions @ pooled  # (R,)
        agreement = float(
            _softmax(self.captions @ prompt / self.text_temperature)
            @ _softmax(looks / self.vision_temperature)
        )
        return agreement, self.names[int(np.argmax(looks))]

    def named_by(self, prompt: np.ndarray) -> str:
        """The category `prompt (D,)` names most likely (its nearest caption)."""
        return self.names[int(np.argmax(self.captions @ prompt))]


# ---- data -------------------------------------------------------------------------------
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


@dataclass(frozen=True)
class Segmentation:
    """The prompted object of one view.

    Per-point arrays share their row order: `points_world (N, 3) float32`,
    `normals_world (N, 3) float32` (unit, oriented toward the camera), `colors_rgb (N, 3)
    uint8`, `features (N, D) float32` (raw, unit-norm vision features, not language
    aligned) and `uv (N, 2) int32` (the pixel each point came from; with voxel downsampling,
    the first pixel of the voxel). `mask (H, W) bool` is the full-resolution pixel mask.
    `scores` holds every candidate's cosine with the prompt, in candidate order, and
    `candidate_bboxes` their boxes; `index` is the winner's position. `timings_s` is the
    wall time per stage, seconds.
    """

    mask: np.ndarray
    bbox_xyxy: BBox
    uv: np.ndarray
    points_world: np.ndarray
    normals_world: np.ndarray
    colors_rgb: np.ndarray
    features: np.ndarray
    score: float
    scores: tuple[float, ...]
    candidate_bboxes: tuple[BBox, ...]
    index: int
    timings_s: dict[str, float] = field(default_factory=dict)
    voxel_size_m: float | None = None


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


def validate_prompt_feature(prompt_feature: np.ndarray, feature_dim: int) -> np.ndarray:
    """The prompt's text feature as a unit (D,) float32; `BadRequestError` if unusable."""
    feature = np.asarray(prompt_feature, dtype=np.float32)
    if feature.ndim != 1 or feature.size == 0:
        raise BadRequestError(
            f"prompt_feature must be a non-empty (D,) vector, got {feature.shape}"
        )
    if feature.size != feature_dim:
        raise BadRequestError(
            f"prompt_feature has {feature.size} dims but the backend's features have {feature_dim}"
        )
    if not np.isfinite(feature).all() or float(np.linalg.norm(feature)) < 1e-8:
        raise BadRequestError("prompt_feature must be finite and non-zero")
    return normalize(feature)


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


@contextmanager
def _timed(timings_s: dict[str, float], stage: str) -> Iterator[None]:
    start = time.perf_counter()
    try:
        yield
    finally:
        timings_s[stage] = timings_s.get(stage, 0.0) + time.perf_counter() - start


def _fill_small_holes(mask: np.ndarray, fillable: np.ndarray, max_hole_px: int) -> np.ndarray:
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
        height, width = view.shape
        with _timed(timings_s, "backproject"):
            points_world, uv = backproject(view.depth_m, view.K, view.T_world_camera)
            flat = uv[:, 1].astype(np.int64) * width + uv[:, 0]
        with _timed(timings_s, "flying"):
            flying = flying_pixels(view.depth_m, config.flying_jump_m).ravel()
            keep = ~flying[flat]
        with _timed(timings_s, "plane"):
            plane = fit_table_plane(points_world, view.camera_position_world, config)
            height_m = plane.signed_distance(points_world)
            min_height_m = max(
                config.above_plane_min_m, config.above_plane_sigmas * plane.residual_m
            )
            above = keep & (height_m > min_height_m) & (height_m < config.max_height_m)
        with _timed(timings_s, "cluster"):
            object_index = np.flatnonzero(above)  # rows of points_world above the table
            if len(object_index) == 0:
                return []
            inverse, first = voxel_indices(points_world[object_index], config.cluster_voxel_m)
            centroids = voxel_mean(points_world[object_index], inverse, len(first))
            cloud = o3d.geometry.PointCloud(
                o3d.utility.Vector3dVector(centroids.astype(np.float64))
            )
            voxel_labels = np.asarray(
                cloud.cluster_dbscan(config.dbscan_eps_m, config.dbscan_min_points), dtype=np.int64
            )
            labels = voxel_labels[inverse]  # (len(object_index),), -1 = noise
        with _timed(timings_s, "masks"):
            return self._masks(view, points_world, flat, object_index, labels, flying, above)

    def _masks(
        self,
        view: RGBDView,
        points_world: np.ndarray,
        flat: np.ndarray,
        object_index: np.ndarray,
        labels: np.ndarray,
        flying: np.ndarray,
        above: np.ndarray,
    ) -> list[Candidate]:
        """Full-resolution masks of the clusters, small holes filled, specks dropped."""
        config = self.config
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
            crop = _fill_small_holes(crop, fillable[y0:y1, x0:x1], config.max_hole_px)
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


# ---- prompted segmentation ------------------------------------------------------------
def padded_box(bbox_xyxy: BBox, height: int, width: int, config: SegmentConfig) -> BBox:
    """`bbox_xyxy` grown by the crop padding on every side, clipped to the image."""
    x0, y0, x1, y1 = bbox_xyxy
    pad = max(config.crop_pad_min_px, int(round(config.crop_pad_fraction * max(x1 - x0, y1 - y0))))
    return (max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, width), min(y1 + pad, height))


def _normals_toward_camera(
    points_world: np.ndarray, camera_position_world: np.ndarray, knn: int
) -> np.ndarray:
    """(N, 3) float32 unit normals from k nearest neighbours, flipped to face the camera."""
    if len(points_world) < 3:
        direction = camera_position_world[None, :] - points_world
        return normalize(direction)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_world.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=knn))
    cloud.orient_normals_towards_camera_location(camera_position_world.astype(np.float64))
    return np.asarray(cloud.normals, dtype=np.float32)


def _merge_parts(
    candidates: list[Candidate],
    scores: list[float],
    best: int,
    threshold: float,
    config: SegmentConfig,
    eligible: Callable[[int], bool] | None = None,
) -> list[int]:
    """The winner and the candidates that join it, grown transitively. A candidate joins
    when its mask touches a member's in the image (within `merge_gap_px`) and either

    - it scores at least `merge_score_ratio` of the winner (and is `eligible`, when given)
      and touches the winner or another member that joined by its score: occlusion splits
      one object at a depth jump, so the pieces are far apart in 3D but adjacent in the
      image, and each must look like the prompt; or
    - it comes within `join_gap_m` of a member in 3D, whatever it scores: a thin junction
      splits one object into pieces near in 3D too, of which one may look nothing like the
      prompt (a screwdriver's handle without its shaft).

    A piece joined by nearness does not extend the reach of the score rule, so a
    neighbour that only touches it (another object that happens to score well) stays out.
    """
    floor = config.merge_score_ratio * scores[best]
    matching = {
        i
        for i in range(len(candidates))
        if i != best and scores[i] >= floor and (eligible is None or eligible(i))
    }
    joins_near = config.join_gap_m > 0
    pending = [i for i in range(len(candidates)) if i != best and (joins_near or i in matching)]
    members = [best]
    scored_members = [best]  # the winner and those that joined by their score
    gap_px = config.merge_gap_px
    structure = np.ones((2 * gap_px + 1,) * 2, dtype=bool)

    # Pure in (i, j) and asked again on every pass of the growth loop: computed once.
    @cache
    def touches(i: int, j: int) -> bool:
        """Whether candidate i's mask comes within `merge_gap_px` of candidate j's."""
        (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = (
            candidates[i].bbox_xyxy,
            candidates[j].bbox_xyxy,
        )
        x0, y0 = max(ax0, bx0 - gap_px), max(ay0, by0 - gap_px)
        x1, y1 = min(ax1, bx1 + gap_px), min(ay1, by1 + gap_px)
        if x0 >= x1 or y0 >= y1:
            return False  # the boxes are farther apart than the gap
        # j's mask dilated by the gap on the window where i's box meets j's padded box,
        # from a crop padded by the gap so that the dilation sees every pixel it needs.
        py0, px0 = max(y0 - gap_px, 0), max(x0 - gap_px, 0)
        padded = candidates[j].mask[py0 : y1 + gap_px, px0 : x1 + gap_px]
        grown = ndimage.binary_dilation(padded, structure)[y0 - py0 : y1 - py0, x0 - px0 : x1 - px0]
        return bool((grown & candidates[i].mask[y0:y1, x0:x1]).any())

    @cache
    def near(i: int, j: int) -> bool:
        """Whether candidate i comes within `join_gap_m` of candidate j in 3D."""
        a, b = candidates[i].points_world, candidates[j].points_world
        gap = config.join_gap_m
        # Only the points of each within the gap of the other's box can be that close.
        a = a[np.all((a >= b.min(axis=0) - gap) & (a <= b.max(axis=0) + gap), axis=1)]
        if len(a) == 0:
            return False
        b = b[np.all((b >= a.min(axis=0) - gap) & (b <= a.max(axis=0) + gap), axis=1)]
        if len(b) == 0:
            return False
        small, large = (a, b) if len(a) <= len(b) else (b, a)
        distance, _ = cKDTree(small).query(large, k=1, distance_upper_bound=gap)
        return bool(np.isfinite(distance).any())

    grown = True
    while grown and pending:
        grown = False
        for i in list(pending):
            scored = i in matching and any(touches(i, j) for j in scored_members)
            if not scored and not (
                joins_near
                and any(touches(i, j) for j in members)
                and any(near(i, j) for j in members)
            ):
                continue
            members.append(i)
            if scored:
                scored_members.append(i)
            pending.remove(i)
            grown = True
    return members


def _winner(
    scores: list[float],
    agreements: list[float],
    threshold: float,
    config: SegmentConfig,
    category_check: CategoryCheck | None,
) -> int:
    """The candidate that wins the prompt: the best score, or, with the category check
    and `select_agreement_ratio`, the best score among the candidates above `threshold`
    whose category agreement is at least that fraction of the best such agreement (an
    object that merely scores a little better but looks like another category loses).
    """
    best = int(np.argmax(scores))
    if category_check is None or config.select_agreement_ratio <= 0:
        return best
    above = [i for i, score in enumerate(scores) if score >= threshold]
    most = max((agreements[i] for i in above), default=0.0)
    if most < category_check.min_agreement:
        return best  # refused by the check below, as by the score alone
    floor = config.select_agreement_ratio * most
    return max((i for i in above if agreements[i] >= floor), key=scores.__getitem__)


def _nothing(_: int) -> bool:
    """No candidate may join by its score."""
    return False


def _union(candidates: list[Candidate], members: list[int]) -> Candidate:
    mask = np.zeros_like(candidates[members[0]].mask)
    for i in members:
        mask |= candidates[i].mask
    ys, xs = np.nonzero(mask)
    return Candidate(
        mask=mask,
        bbox_xyxy=(int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1),
        uv=np.concatenate([candidates[i].uv for i in members]),
        points_world=np.concatenate([candidates[i].points_world for i in members]),
    )


def segment(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    prompt_feature: np.ndarray,
    backend: VisionLanguageBackend,
    *,
    config: SegmentConfig = DEFAULT_CONFIG,
    threshold: float | None = None,
    segmenter: str | Segmenter = DEFAULT_SEGMENTER,
    voxel_size_m: float | None = None,
    category_check: CategoryCheck | None = None,
    part_prompt: bool = False,
) -> Segmentation:
    """The object of one RGB-D view that `prompt_feature (D,)` describes best.

    Each candidate of `segmenter` is scored by the cosine between the prompt feature and
    the mask-pooled, unit-normalised features `backend.encode_crop` gives at its pixels
    (crop = the candidate's box, padded). The best one wins if its score reaches
    `threshold` (default `config.threshold`; each backend has its own scale). With
    `voxel_size_m`, the output cloud keeps one point per voxel: the mean point, the features
    and colour of the voxel's first pixel, normals estimated on the downsampled points.

    With `category_check`, the winner must also look like the category the prompt names
    (see `CategoryCheck`), among the candidates that agree best with it
    (`SegmentConfig.select_agreement_ratio`), and so must each neighbour merged into it by
    its score (`merge_same_category`).

    With `part_prompt` (the prompt names a part of an object: "the handle of the drill"),
    no piece joins the winner by its score: the winner is the piece that matches the part
    best, and the object's other pieces stay out of the cloud (the planner keeps clear of
    them, as of any other point of the view). Pieces near in 3D (a thin junction) still
    join (docs/benchmark.md, "A part prompt's cloud").

    Raises `BadRequestError` for malformed arrays, `NotFoundError` when the view has no
    candidate, none reaches the threshold, or the winner fails the category check
    (`details`: "best_score", "scores"; "looks_like", "category_agreement").
    """
    timings_s: dict[str, float] = {}
    start = time.perf_counter()
    with _timed(timings_s, "validate"):
        view = validate_view(rgb, depth_m, K, T_world_camera)
        prompt = validate_prompt_feature(prompt_feature, int(backend.feature_dim))
        if voxel_size_m is not None and not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
            raise BadRequestError(f"voxel_size_m must be positive or None, got {voxel_size_m}")
    threshold = config.threshold if threshold is None else float(threshold)
    if isinstance(segmenter, str):
        segmenter = make_segmenter(segmenter, config)
    candidates = segmenter.candidates(view, timings_s)
    if not candidates:
        raise NotFoundError(
            "no candidate object in the view (nothing stands on the table)",
            details={"best_score": None, "scores": []},
        )

    height, width = view.shape
    boxes = [padded_box(c.bbox_xyxy, height, width, config) for c in candidates]
    with _timed(timings_s, "encode"):
        # One network batch when the backend offers it (not part of the contract).
        encode_crops = getattr(backend, "encode_crops", None)
        if callable(encode_crops):
            dense_crops = list(encode_crops(view.rgb, boxes))
        else:
            dense_crops = [backend.encode_crop(view.rgb, box) for box in boxes]
    scores: list[float] = []
    pooled: list[np.ndarray] = []  # (D,) unit mean feature of each candidate
    with _timed(timings_s, "pool"):
        for candidate, dense in zip(candidates, dense_crops, strict=True):
            # An even subsample scores as well as all pixels; only the winner needs them all.
            step = max(1, -(-len(candidate.uv) // config.score_max_pixels))
            features = dense.sample(candidate.uv[::step])  # (<= score_max_pixels, D)
            pooled.append(normalize(features.mean(axis=0)))
            scores.append(float(pooled[-1] @ prompt))
    # (agreement, looks like) of each candidate, with the category check
    judged = [category_check.judge(prompt, p) for p in pooled] if category_check else []
    best = _winner(scores, [a for a, _ in judged], threshold, config, category_check)
    if scores[best] < threshold:
        raise NotFoundError(
            f"no object in the view matches the prompt: best score {scores[best]:.3f} is "
            f"below the threshold {threshold:.3f}; try another view",
            details={"best_score": scores[best], "scores": scores, "threshold": threshold},
        )
    # which candidates may be merged into the winner by their score; None: any
    eligible: Callable[[int], bool] | None = _nothing if part_prompt else None
    if category_check is not None:
        agreement, looks_like = judged[best]
        if agreement < category_check.min_agreement:
            raise NotFoundError(
                f"no object in the view matches the prompt: the best candidate (score "
                f"{scores[best]:.3f}) looks like a {looks_like}, and its category agrees with "
                f"the prompt's only {agreement:.3f} (below {category_check.min_agreement:g}); "
                "try another view",
                details={
                    "best_score": scores[best],
                    "scores": scores,
                    "threshold": threshold,
                    "looks_like": looks_like,
                    "category_agreement": agreement,
                },
            )
        # A neighbour joins by its score only if it too looks like what the prompt names:
        # a soup can standing against a sugar box scores well enough to merge the box.
        # With `merge_same_category`, it must look most like that very category, not
        # merely agree a little (a drill beside the headphones agrees 0.17 with "the
        # headphones"; docs/benchmark.md, "Neighbours merged in").
        if not part_prompt:
            named = category_check.named_by(prompt)
            eligible = [
                a >= category_check.min_agreement
                and (looks == named or not config.merge_same_category)
                for a, looks in judged
            ].__getitem__

    with _timed(timings_s, "merge"):
        members = _merge_parts(candidates, scores, best, threshold, config, eligible)
    if len(members) == 1:
        winner, dense = candidates[best], dense_crops[best]
    else:
        # One object over-segmented (a depth jump between a teddy's head and body): the
        # parts that also match the prompt and touch the winner join it, re-encoded as one.
        winner = _union(candidates, members)
        with _timed(timings_s, "encode"):
            dense = backend.encode_crop(
                view.rgb, padded_box(winner.bbox_xyxy, height, width, config)
            )
    uv, points_world = winner.uv, winner.points_world
    if voxel_size_m is not None:
        # Downsample before reading features: one feature per voxel, at its first pixel.
        with _timed(timings_s, "downsample"):
            inverse, first = voxel_indices(points_world, voxel_size_m)
            points_world = voxel_mean(points_world, inverse, len(first))
            uv = uv[first]
    with _timed(timings_s, "features"):
        features = dense.sample(uv)  # (N, D) raw per-pixel features
    with _timed(timings_s, "normals"):
        normals_world = _normals_toward_camera(
            points_world, view.camera_position_world, config.normal_knn
        )
    colors_rgb = view.rgb[uv[:, 1], uv[:, 0]]
    timings_s["total"] = time.perf_counter() - start
    log.debug("segmented %d candidates, scores %s, timings %s", len(candidates), scores, timings_s)
    return Segmentation(
        mask=winner.mask,
        bbox_xyxy=winner.bbox_xyxy,
        uv=uv,
        points_world=np.ascontiguousarray(points_world, dtype=np.float32),
        normals_world=np.ascontiguousarray(normals_world, dtype=np.float32),
        colors_rgb=np.ascontiguousarray(colors_rgb, dtype=np.uint8),
        features=np.ascontiguousarray(features, dtype=np.float32),
        score=scores[best],
        scores=tuple(scores),
        candidate_bboxes=tuple(c.bbox_xyxy for c in candidates),
        index=best,
        timings_s=timings_s,
        voxel_size_m=voxel_size_m,
    )
