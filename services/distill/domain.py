"""Sparse-view feature distillation, as pure functions on arrays (no Zenoh, no I/O).

What lives here (paper Sec. III-B, design.md section 2 steps 3-6):

- `fuse_views`: the object clouds of a demo's views -> one cloud with per-point *raw*
  vision features; optional cross-view outlier pruning, then optional voxel downsampling.
- `enhance`: Eq. 1, language feature enhancement, as the per-point scalar
  `a_i = sigmoid(<f_vis(x_i), f_lan> / ||f_lan||^2)`; the aligned feature is `a_i * f_lan`.
- `align`: Eq. 2-3, test-time language alignment, on the demo and the test side at once,
  in one of three named modes (`MODES`). It runs at query time from stored raw features,
  because it depends on the test prompt.
- `retrieve`: demo retrieval (F3RM strategy): rank a primitive's demos by the cosine of
  their grasp feature with the test prompt's language feature.

Frames, shapes, dtypes:
- points and normals are in the world frame, metres: `points_world` (N, 3) float32,
  `normals_world` (N, 3) float32 (unit); `colors_rgb` (N, 3) uint8.
- vision features `features` (N, D) float32 (float16 accepted where noted), as the
  vision-language backend gives them (unit norm per point, un-aligned).
- language features (D,) float32, any non-zero norm (backends give unit norm).

Rank-1 form (design.md, "A consequence worth exploiting"): every aligned feature is a
scalar times one language vector, so an aligned field is stored as `scalars` (N,) and one
`direction` (D,), never as an (N, D) matrix; `FeatureField.dense()` expands it when needed.

Modes (paper, Table "Ablation study on different alignment strategies"):
- `none`: "No alignment ... a direct feature fusing": raw vision features on both sides.
- `enhance`: "+ Language Feature Enhancement ... simply projects vision features onto demo
  prompt language features without test-time feature alignment": Eq. 1 on both sides
  with the *demo* prompt's feature (the demo cloud and the test cloud onto f_lan_demo),
  as the issue puts it, "Eq. 1 on the demo prompt's language feature only". The test
  prompt then plays no part in the fields (branch "demo"). An earlier reading, each side
  onto its own prompt's feature, is LensDFF with the `s >= tau` branch forced; it
  measured 0.0 % held > 3 s (docs/benchmark.md).
- `lensdff`: Eq. 1 + Eq. 2-3 on both sides ("The same strategy applies to test objects as
  well with the same threshold").
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

import numpy as np
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.messages import CLOUD_VOXEL_M, RetrievalRule
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)

Mode = Literal["none", "enhance", "lensdff"]
MODES: tuple[str, ...] = Mode.__args__  # type: ignore[attr-defined]

# Which direction each side used: each its own prompt's feature (Eq. 2, s >= tau), both
# the fused (f_demo + f_test) / 2 (Eq. 2, s < tau), both the demo prompt's (mode
# `enhance`), or raw features (mode `none`).
Branch = Literal["own", "fused", "demo", "raw"]

CLIP_BACKEND = "clip"
MINILM_BACKEND = "embedded-minilm-v1"

_TAU_BY_BACKEND: Mapping[str, float] = MappingProxyType(
    {
        # Paper, Sec. III-B: tau = 0.63 for CLIP text features, tuned in simulation.
        CLIP_BACKEND: 0.63,
        # Tuned by grasp success in simulation as the paper did for CLIP (`lensdff tune tau`,
        # 21 validation targets on the demo objects, each grasped with the demos of the
        # other objects, 10 grasps per branch). Held > 3 s with each side's own language
        # vector: 2 of 210 grasps; with the fused vector: 78 of 210. Success by tau: 1.0 %
        # up to 0.15, 7.6 % at 0.30, 27.1 % at 0.40, 34.3 % at 0.50-0.60, 37.1 % from
        # 0.65 (every validation pair then fuses; its s ranged 0.18-0.63). 0.65 is the
        # smallest tau of the best success. Before tuning it was 0.60, from MiniLM cosines
        # of prompt pairs (same object reworded 0.62-0.84, different objects 0.31-0.50).
        MINILM_BACKEND: 0.65,
    }
)


@dataclass(frozen=True)
class DistillConfig:
    """Tunables of distillation; the one source of truth for tau and the fusion defaults."""

    # Eq. 2 threshold per vision-language backend name (`VisionLanguageBackend.name`).
    tau_by_backend: Mapping[str, float] = field(default_factory=lambda: _TAU_BY_BACKEND)
    # Voxel edge for downsampling the fused demo cloud; None keeps every point.
    voxel_m: float | None = CLOUD_VOXEL_M
    # Cross-view pruning: a point needs at least `prune_min_neighbours` points of *other*
    # views within `prune_radius_m`, or it is dropped (depth-edge and mask-bleed outliers
    # are seen by one view only). Only applies with two or more non-empty views.
    prune: bool = True
    prune_radius_m: float = 0.005
    prune_min_neighbours: int = 1
    mode: Mode = "lensdff"
    # Demo retrieval (`retrieve`): "validated" ranks by the demos' validation tallies where
    # `lensdff tune demos` made them (the paper's rule otherwise), "language" is the
    # paper's rule always. Each tally is shrunk towards the pooled rate by this many grasps.
    retrieval: RetrievalRule = "validated"
    validation_prior_grasps: float = 10.0

    def tau_for(self, backend: str) -> float:
        """Eq. 2 threshold for `backend`; BadRequestError if none is configured."""
        try:
            return float(self.tau_by_backend[backend])
        except KeyError:
            known = ", ".join(sorted(self.tau_by_backend))
            raise BadRequestError(
                f"no tau configured for vision-language backend {backend!r} "
                f"(configured: {known}); add it to DistillConfig.tau_by_backend"
            ) from None


# ---- data -------------------------------------------------------------------------------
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


@dataclass(frozen=True)
class FeatureField:
    """A distilled cloud, ready for grasp features (design.md section 2 step 5).

    Rank-1 (modes `enhance`, `lensdff`): `scalars` (N,) float32 and `direction` (D,)
    float32 are set and `features` is None; the aligned feature of point i is
    `scalars[i] * direction` (Eq. 1). `direction` is exactly the f_lan of Eq. 1, not
    normalised (the fused (f_demo + f_test) / 2 is shorter than unit).
    Dense (mode `none`): `features` (N, D) is set (the raw vision features, as stored) and
    `scalars`, `direction` are None.
    """

    points_world: np.ndarray  # (N, 3) float32, metres
    normals_world: np.ndarray  # (N, 3) float32, unit
    scalars: np.ndarray | None  # (N,) float32 in (0, 1)
    direction: np.ndarray | None  # (D,) float32
    features: np.ndarray | None  # (N, D) float32 or float16

    @property
    def is_rank1(self) -> bool:
        return self.direction is not None

    @property
    def num_points(self) -> int:
        return int(self.points_world.shape[0])

    @property
    def dim(self) -> int:
        if self.direction is not None:
            return int(self.direction.shape[0])
        assert self.features is not None
        return int(self.features.shape[1])

    def dense(self) -> np.ndarray:
        """The per-point features as an (N, D) float32 matrix (allocates N x D)."""
        if self.direction is not None:
            assert self.scalars is not None
            return self.scalars[:, None] * self.direction[None, :]
        assert self.features is not None
        return np.asarray(self.features, dtype=np.float32)


@dataclass(frozen=True)
class AlignedPair:
    """The demo and test fields after alignment, and how they were aligned.

    `s` is Eq. 3's cosine of the two prompts' language features (computed in every mode);
    `branch` is "own" (each side its own prompt's feature: s >= tau in mode `lensdff`),
    "fused" (both sides (f_demo + f_test) / 2: s < tau in mode `lensdff`), "demo" (both
    sides the demo prompt's feature: mode `enhance`) or "raw" (mode `none`).
    """

    demo: FeatureField
    test: FeatureField
    s: float
    tau: float
    mode: str
    branch: str

    @property
    def direction_cosine(self) -> float | None:
        """Cosine between the demo and test directions (c in design.md's a^2 + b^2 - 2abc
        with unit directions): s for branch "own", 1 for "fused" and "demo", None for "raw"."""
        if self.demo.direction is None or self.test.direction is None:
            return None
        return _cosine(self.demo.direction, self.test.direction)


@dataclass(frozen=True)
class RetrievalScore:
    demo_id: str
    score: float  # cosine(grasp feature, test prompt language feature), in [-1, 1]
    validated: float | None = None  # estimated validation success ("validated" rule)


@dataclass(frozen=True)
class Retrieval:
    """`best` is the chosen demo id; `ranking` lists every candidate, best first."""

    best: str
    ranking: tuple[RetrievalScore, ...]


# ---- validation helpers -----------------------------------------------------------------
def _matrix(value: object, name: str, cols: int | None = None) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim != 2 or (cols is not None and array.shape[1] != cols):
        want = f"(N, {cols})" if cols is not None else "(N, D)"
        raise BadRequestError(f"{name} must have shape {want}, got {array.shape}")
    return array


def _language(value: object, name: str, dim: int | None = None) -> np.ndarray:
    vector = np.asarray(value, dtype=np.float32)
    if vector.ndim != 1 or vector.shape[0] == 0:
        raise BadRequestError(f"{name} must be a (D,) vector, got shape {vector.shape}")
    if dim is not None and vector.shape[0] != dim:
        raise BadRequestError(
            f"{name} has dimension {vector.shape[0]} but the features have dimension {dim} "
            "(were they made by different vision-language backends?)"
        )
    if not np.all(np.isfinite(vector)):
        raise BadRequestError(f"{name} has NaN or inf entries")
    if not np.any(vector):
        raise BadRequestError(f"{name} is the zero vector (it has no direction)")
    return vector


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 3: a.b / (|a| |b|), in float64 for a stable threshold comparison."""
    a64 = a.astype(np.float64)
    b64 = b.astype(np.float64)
    return float(a64 @ b64 / (np.linalg.norm(a64) * np.linalg.norm(b64)))


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise BadRequestError(f"unknown distill mode {mode!r}; expected one of {MODES}")


_MATVEC_ROWS = 256  # rows per BLAS call: below OpenBLAS's threading threshold, fits L2


def _matvec(matrix: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """(N, D) float32/16 @ (D,) float32 -> (N,) float32, in blocks of `_MATVEC_ROWS` rows.

    Why blocks: one big matvec wakes every OpenBLAS thread, which on a loaded machine cost
    5-15 ms per call where single-threaded blocks take 0.3-3 ms; float16 blocks are
    converted into one reused float32 buffer instead of an N x D copy.
    """
    out = np.empty(matrix.shape[0], dtype=np.float32)
    buffer = (
        None
        if matrix.dtype == np.float32
        else np.empty((_MATVEC_ROWS, matrix.shape[1]), np.float32)
    )
    for start in range(0, matrix.shape[0], _MATVEC_ROWS):
        block = matrix[start : start + _MATVEC_ROWS]
        if buffer is not None:
            converted = buffer[: len(block)]
            converted[...] = block
            block = converted
        np.matmul(block, vector, out=out[start : start + len(block)])
    return out


# ---- Eq. 1 ------------------------------------------------------------------------------
def enhance(features: np.ndarray, language: np.ndarray, name: str = "features") -> np.ndarray:
    """Eq. 1 coefficient: features (N, D) float32/16, language (D,) -> scalars (N,) float32.

    scalars_i = sigmoid(<features_i, language> / ||language||^2); the aligned feature is
    scalars_i * language. Non-finite features are refused: any NaN/inf in a row makes its
    projection non-finite, so the check costs N values, not N x D.
    """
    features = _matrix(features, name)
    if features.shape[0] == 0:
        raise BadRequestError(f"{name} is empty (no points)")
    language = _language(language, "language feature", features.shape[1])
    with np.errstate(over="ignore", invalid="ignore"):
        projection = _matvec(features, language / np.float32(language @ language))
    if not np.all(np.isfinite(projection)):
        bad = int(np.flatnonzero(~np.isfinite(projection))[0])
        raise BadRequestError(f"{name} has NaN, inf or overflowing entries (row {bad})")
    # Numerically stable sigmoid: exp of a non-positive number only.
    exp_neg_abs = np.exp(-np.abs(projection))
    return np.where(
        projection >= 0, 1.0 / (1.0 + exp_neg_abs), exp_neg_abs / (1.0 + exp_neg_abs)
    ).astype(np.float32)


# ---- Eq. 2-3 ----------------------------------------------------------------------------
def align(
    demo: Cloud,
    demo_language: np.ndarray,
    test: Cloud,
    test_language: np.ndarray,
    mode: str,
    tau: float,
) -> AlignedPair:
    """Align a demo cloud and a test cloud for grasp matching (Eq. 1-3).

    demo_language, test_language: (D,) language features of the demo and test prompts.
    mode: one of `MODES`; tau: Eq. 2 threshold (`DistillConfig.tau_for(backend)`).
    lensdff: s = cos(f_demo, f_test) (Eq. 3); if s >= tau the demo side is projected on
    f_demo and the test side on f_test, else both on (f_demo + f_test) / 2 (Eq. 2).
    """
    _check_mode(mode)
    if not np.isfinite(tau) or not -1.0 <= tau <= 1.0:
        raise BadRequestError(f"tau must be a cosine in [-1, 1], got {tau}")
    demo = _check_cloud(demo, "demo cloud")
    test = _check_cloud(test, "test cloud")
    if demo.dim != test.dim:
        raise BadRequestError(
            f"demo features have dimension {demo.dim} but test features {test.dim} "
            "(were they made by different vision-language backends?)"
        )
    demo_language = _language(demo_language, "demo language feature", demo.dim)
    test_language = _language(test_language, "test language feature", test.dim)
    s = _cosine(demo_language, test_language)

    if mode == "none":
        # Raw features are checked here because no projection will do it.
        for cloud, name in ((demo, "demo features"), (test, "test features")):
            if not np.all(np.isfinite(cloud.features)):
                raise BadRequestError(f"{name} have NaN or inf entries")
        return AlignedPair(
            demo=_dense_field(demo), test=_dense_field(test), s=s, tau=tau, mode=mode, branch="raw"
        )
    if mode == "enhance":
        demo_direction, test_direction, branch = demo_language, demo_language, "demo"
    elif s >= tau:
        demo_direction, test_direction, branch = demo_language, test_language, "own"
    else:
        fused = ((demo_language + test_language) / 2).astype(np.float32)
        if not np.any(fused):
            raise BadRequestError(
                "demo and test language features are opposite; their mean (Eq. 2) is zero"
            )
        demo_direction, test_direction, branch = fused, fused, "fused"
    return AlignedPair(
        demo=_rank1_field(demo, demo_direction, "demo features"),
        test=_rank1_field(test, test_direction, "test features"),
        s=s,
        tau=tau,
        mode=mode,
        branch=branch,
    )


def _rank1_field(cloud: Cloud, direction: np.ndarray, name: str) -> FeatureField:
    return FeatureField(
        points_world=cloud.points_world,
        normals_world=cloud.normals_world,
        scalars=enhance(cloud.features, direction, name),
        direction=direction,
        features=None,
    )


def _dense_field(cloud: Cloud) -> FeatureField:
    return FeatureField(
        points_world=cloud.points_world,
        normals_world=cloud.normals_world,
        scalars=None,
        direction=None,
        features=cloud.features,
    )


# ---- view fusion ------------------------------------------------------------------------
def _check_cloud(cloud: Cloud, name: str) -> Cloud:
    """Shapes, dtypes and lengths of a cloud; points and normals finite; BadRequestError."""
    points = _matrix(cloud.points_world, f"{name} points_world", 3)
    normals = _matrix(cloud.normals_world, f"{name} normals_world", 3)
    colors = _matrix(cloud.colors_rgb, f"{name} colors_rgb", 3)
    features = _matrix(cloud.features, f"{name} features")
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
    prune_radius_m: float = DistillConfig.prune_radius_m,
    prune_min_neighbours: int = DistillConfig.prune_min_neighbours,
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
        cloud = _check_cloud(view, f"view {index}")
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


# ---- retrieval --------------------------------------------------------------------------
def retrieve(
    candidates: Sequence[tuple[str, np.ndarray]],
    test_language: np.ndarray,
    validation: Mapping[str, tuple[int, int]] | None = None,
    prior_grasps: float = 10.0,
) -> Retrieval:
    """Pick a demo for the test prompt among one primitive's demos.

    candidates: (demo_id, grasp_feature (D,)) for the demos of the requested primitive;
    test_language: (D,). Without `validation` (or when no candidate has a tally in it) this
    is the paper's rule: the demo whose grasp feature is most cosine-similar to the test
    prompt. validation: demo_id -> (held, grasps) from grasps planned with that demo on
    validation objects (`lensdff tune demos`); then candidates rank by their estimated
    success first, the cosine second. The estimate shrinks each tally towards the
    candidates' pooled rate by `prior_grasps` grasps, (held + prior * pooled) / (grasps +
    prior), so a demo with few or no validation grasps sits near the average rather than
    at an extreme. Ties keep the candidates' order. NotFoundError when empty.
    """
    if len(candidates) == 0:
        raise NotFoundError("no demo of this primitive to retrieve; add one first")
    test_language = _language(test_language, "test language feature")
    if not (math.isfinite(prior_grasps) and prior_grasps > 0):
        raise BadRequestError(f"prior_grasps must be positive, got {prior_grasps}")
    tallies = {
        demo_id: validation[demo_id]
        for demo_id, _ in candidates
        if validation is not None and demo_id in validation
    }
    pooled = None
    if tallies:
        pooled = sum(h for h, _ in tallies.values()) / sum(n for _, n in tallies.values())
    scores = []
    for demo_id, grasp_feature in candidates:
        vector = _language(grasp_feature, f"grasp feature of demo {demo_id!r}", test_language.size)
        validated = None
        if pooled is not None:
            held, grasps = tallies.get(demo_id, (0, 0))
            validated = (held + prior_grasps * pooled) / (grasps + prior_grasps)
        scores.append(
            RetrievalScore(
                demo_id=demo_id, score=_cosine(vector, test_language), validated=validated
            )
        )
    ranking = tuple(sorted(scores, key=lambda item: (-(item.validated or 0.0), -item.score)))
    return Retrieval(best=ranking[0].demo_id, ranking=ranking)
