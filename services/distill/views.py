"""View fusion (paper Sec. III-B; docs/method.md): a demo's or a test object's per-view
clouds -> one cloud with per-point *raw* vision features, as pure functions on arrays.

`fuse_views` concatenates the views (world frame), optionally prunes points that no other
view supports (depth-edge and mask-bleed outliers are seen by one view only), then
optionally downsamples to one point per voxel (`voxel_downsample`).

Frames, shapes, dtypes: `points_world` (N, 3) float32 metres, `normals_world` (N, 3)
float32 unit, `colors_rgb` (N, 3) uint8, `features` (N, D) float32 (float16 accepted where
noted), as the vision-language backend gives them (unit norm per point, un-aligned).

No torch here: the demo store (`store.py`) and its offline tool import `Cloud`. Serving a
request, fusion stops with the typed `timeout` at the request's deadline (between views'
pruning passes, before downsampling; `lensdff.shared.deadline`, a no-op outside one).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from lensdff.shared.deadline import check_deadline
from lensdff.shared.errors import BadRequestError
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)

# Cross-view pruning defaults (`DistillConfig` uses them): a point needs this many points
# of *other* views within this radius.
PRUNE_RADIUS_M = 0.005
PRUNE_MIN_NEIGHBOURS = 1


@dataclass(frozen=True)
class Cloud:
    """One object's points with raw vision features: a single view, or views fused.

    `view_index` (N,) int16 says which view each point came from (0-based, in the order
    given to `fuse_views`); after voxel downsampling it is the view most of a voxel's points
    came from.
    """

    points_world: np.ndarray  # (N, 3) float32, metres
    normals_world: np.ndarray  # (N, 3) float32, unit
    colors_rgb: np.ndarray  # (N, 3) uint8
    features: np.ndarray  # (N, D) float32 or float16, raw vision features
    view_index: np.ndarray | None = None  # (N,) int16

    @property
    def num_points(self) -> int:
        return int(self.points_world.shape[0])

    @property
    def dim(self) -> int:
        return int(self.features.shape[1])


def as_matrix(value: object, name: str, cols: int | None = None) -> np.ndarray:
    """`value` as an (N, cols) array (any N; any width when cols is None); BadRequestError
    naming `name` otherwise."""
    array = np.asarray(value)
    if array.ndim != 2 or (cols is not None and array.shape[1] != cols):
        want = f"(N, {cols})" if cols is not None else "(N, D)"
        raise BadRequestError(f"{name} must have shape {want}, got {array.shape}")
    return array


def check_cloud(cloud: Cloud, name: str) -> Cloud:
    """Shapes, dtypes and lengths of a cloud; points and normals finite; BadRequestError."""
    points = as_matrix(cloud.points_world, f"{name} points_world", 3)
    normals = as_matrix(cloud.normals_world, f"{name} normals_world", 3)
    colors = as_matrix(cloud.colors_rgb, f"{name} colors_rgb", 3)
    features = as_matrix(cloud.features, f"{name} features")
    n = points.shape[0]
    if n == 0:
        raise BadRequestError(f"{name} is empty (no points)")
    lengths = (normals.shape[0], colors.shape[0], features.shape[0])
    if lengths != (n, n, n):
        raise BadRequestError(
            f"{name} has {n} points but normals/colors/features have {lengths[0]}/"
            f"{lengths[1]}/{lengths[2]} rows"
        )
    if features.shape[1] == 0:
        raise BadRequestError(f"{name} features have dimension 0")
    if colors.dtype != np.uint8:
        raise BadRequestError(f"{name} colors_rgb must be uint8, got {colors.dtype}")
    if features.dtype not in (np.float32, np.float16):
        raise BadRequestError(f"{name} features must be float32 or float16, got {features.dtype}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))):
        raise BadRequestError(f"{name} points or normals have NaN or inf entries")
    if cloud.view_index is not None and np.asarray(cloud.view_index).shape != (n,):
        raise BadRequestError(f"{name} view_index must have shape ({n},)")
    return Cloud(
        points_world=points.astype(np.float32, copy=False),
        normals_world=normals.astype(np.float32, copy=False),
        colors_rgb=colors,
        features=features,
        view_index=cloud.view_index,
    )


def fuse_views(
    views: Sequence[Cloud],
    voxel_m: float | None = None,
    prune: bool = False,
    prune_radius_m: float = PRUNE_RADIUS_M,
    prune_min_neighbours: int = PRUNE_MIN_NEIGHBOURS,
) -> Cloud:
    """Fuse per-view object clouds (world frame) into one cloud with raw features.

    views: clouds of one object, one per view (features (N_i, D), same D in all views).
    prune: drop points with fewer than `prune_min_neighbours` points of *other* views within
    `prune_radius_m` (a no-op with fewer than two non-empty views).
    voxel_m: if set, one point per occupied voxel of that edge (applied after pruning):
    mean position, mean normal renormalised, mean colour rounded, mean raw feature
    renormalised to unit norm (backend features are unit norm, and Eq. 1's scalar depends
    on the feature's magnitude, so a voxel must not shrink it by averaging).
    Returns a Cloud with float32 features and `view_index` set. Empty views are allowed;
    all views empty is a BadRequestError, as is pruning that removes every point.
    """
    if len(views) == 0:
        raise BadRequestError("no views to fuse")
    checked: list[Cloud] = []
    dims = set()
    for index, view in enumerate(views):
        if np.asarray(view.points_world).shape[:1] == (0,):
            continue
        cloud = check_cloud(view, f"view {index}")
        dims.add(cloud.dim)
        if not np.all(np.isfinite(cloud.features)):
            raise BadRequestError(f"view {index} features have NaN or inf entries")
        checked.append(
            Cloud(
                cloud.points_world,
                cloud.normals_world,
                cloud.colors_rgb,
                cloud.features,
                np.full(cloud.num_points, index, dtype=np.int16),
            )
        )
    if not checked:
        raise BadRequestError(f"all {len(views)} views are empty (no object points)")
    if len(dims) > 1:
        raise BadRequestError(f"views have different feature dimensions {sorted(dims)}")
    if voxel_m is not None and not (np.isfinite(voxel_m) and voxel_m > 0):
        raise BadRequestError(f"voxel_m must be a positive length in metres, got {voxel_m}")

    fused = Cloud(
        points_world=np.concatenate([c.points_world for c in checked]),
        normals_world=np.concatenate([c.normals_world for c in checked]),
        colors_rgb=np.concatenate([c.colors_rgb for c in checked]),
        features=np.concatenate([c.features for c in checked]).astype(np.float32, copy=False),
        view_index=np.concatenate([c.view_index for c in checked if c.view_index is not None]),
    )
    if prune and len(checked) > 1:
        keep = _cross_view_support(fused, prune_radius_m, prune_min_neighbours)
        if not np.any(keep):
            raise BadRequestError(
                f"cross-view pruning removed every point (radius {prune_radius_m} m, "
                f"{prune_min_neighbours} neighbour(s) from other views): are the views "
                "calibrated into the same world frame?"
            )
        logger.debug("cross-view pruning kept %d of %d points", keep.sum(), keep.size)
        fused = _select(fused, keep)
    if voxel_m is not None:
        check_deadline("after fusing the views, before downsampling")
        fused = voxel_downsample(fused, voxel_m)
    return fused


def _select(cloud: Cloud, keep: np.ndarray) -> Cloud:
    return Cloud(
        cloud.points_world[keep],
        cloud.normals_world[keep],
        cloud.colors_rgb[keep],
        cloud.features[keep],
        None if cloud.view_index is None else cloud.view_index[keep],
    )


def _cross_view_support(cloud: Cloud, radius_m: float, min_neighbours: int) -> np.ndarray:
    """(N,) bool: points with >= min_neighbours points of other views within radius_m."""
    if not (np.isfinite(radius_m) and radius_m > 0) or min_neighbours < 1:
        raise BadRequestError(
            f"pruning needs a positive radius and >= 1 neighbour, got {radius_m}, {min_neighbours}"
        )
    assert cloud.view_index is not None
    support = np.zeros(cloud.num_points, dtype=np.int64)
    for view in np.unique(cloud.view_index):
        check_deadline(f"while pruning the fused views (at view {int(view)})")
        in_view = cloud.view_index == view
        tree = cKDTree(cloud.points_world[in_view])
        others = ~in_view
        support[others] += tree.query_ball_point(
            cloud.points_world[others], r=radius_m, return_length=True
        )
    return support >= min_neighbours


def voxel_downsample(cloud: Cloud, voxel_m: float) -> Cloud:
    """One point per occupied voxel of edge `voxel_m` (means; see `fuse_views`)."""
    cells = np.floor(cloud.points_world.astype(np.float64) / voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    if float(np.prod(extent.astype(np.float64))) < 2.0**62:
        # One int64 key per voxel: a 1-D unique is much faster than unique(axis=0).
        keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    num_voxels = counts.shape[0]
    order = np.argsort(inverse, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])

    def mean(values: np.ndarray, dtype: type = np.float64) -> np.ndarray:
        """(N, k) -> (num_voxels, k) means, by sorted segment sums."""
        sums = np.add.reduceat(values[order].astype(dtype, copy=False), starts, axis=0)
        return sums / counts[:, None].astype(dtype)

    normals = _unit_rows(mean(cloud.normals_world))
    features = _unit_rows(mean(cloud.features, np.float32))  # float32: renormalised anyway
    view_index = None
    if cloud.view_index is not None:
        # The majority view of each voxel (ties: the lowest view index).
        num_views = int(cloud.view_index.max()) + 1
        votes = np.zeros((num_voxels, num_views), dtype=np.int64)
        np.add.at(votes, (inverse, cloud.view_index.astype(np.int64)), 1)
        view_index = votes.argmax(axis=1).astype(np.int16)
    return Cloud(
        points_world=mean(cloud.points_world).astype(np.float32),
        normals_world=normals,
        colors_rgb=np.clip(np.rint(mean(cloud.colors_rgb)), 0, 255).astype(np.uint8),
        features=features,
        view_index=view_index,
    )


def _unit_rows(values: np.ndarray) -> np.ndarray:
    """Rows scaled to unit norm, float32; zero rows (e.g. opposite normals) stay zero."""
    norms = np.linalg.norm(values, axis=1, keepdims=True)
    return (values / np.maximum(norms, 1e-12)).astype(np.float32)
