"""Feature alignment (paper Sec. III-B; docs/method.md), as pure functions on arrays.

- `enhance`: Eq. 1, language feature enhancement, as the per-point scalar
  `a_i = sigmoid(<f_vis(x_i), f_lan> / ||f_lan||^2)`; the aligned feature is `a_i * f_lan`.
- `cosine`: Eq. 3, the cosine s of the demo and test prompts' language features.
- `align`: Eq. 2, test-time language alignment, on the demo and the test side at once,
  in one of three named modes (`MODES`). It runs at query time from stored raw features,
  because it depends on the test prompt.
- `fuse_demo_views`, `fuse_test_views`: view fusion (`views.fuse_views`) with this
  configuration's pruning and voxel defaults.

Demo retrieval is in `retrieval.py`, view fusion in `views.py`.

Frames, shapes, dtypes: clouds as in `views.py` (`points_world` (N, 3) float32 metres,
`features` (N, D) float32 or float16 raw vision features); language features (D,)
float32, any non-zero norm (backends give unit norm).

Rank-one form (docs/method.md, "Rank-one fields"): every aligned feature is a scalar times
one language vector, so an aligned field (`lensdff.shared.grasping.features.FeatureField`)
holds `scalars` (N,) and one `direction` (D,), never an (N, D) matrix; `dense_features()`
expands it when needed.

Modes (paper, Table "Ablation study on different alignment strategies"):
- `none`: "No alignment ... a direct feature fusing": raw vision features on both sides.
- `enhance`: "+ Language Feature Enhancement ... simply projects vision features onto demo
  prompt language features without test-time feature alignment": Eq. 1 on both sides
  with the *demo* prompt's feature (the demo cloud and the test cloud onto f_lan_demo),
  as the issue puts it, "Eq. 1 on the demo prompt's language feature only". The test
  prompt then plays no part in the fields (branch "demo").
  Chosen by measurement: docs/experiments/2026-12-13-distill-enhance-mode.md.
- `lensdff`: Eq. 1 + Eq. 2-3 on both sides ("The same strategy applies to test objects as
  well with the same threshold").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

import numpy as np
from lensdff.distill.views import (
    PRUNE_MIN_NEIGHBOURS,
    PRUNE_RADIUS_M,
    Cloud,
    as_matrix,
    check_cloud,
    fuse_views,
)
from lensdff.shared.deadline import check_deadline
from lensdff.shared.errors import BadRequestError
from lensdff.shared.grasping.features import FeatureField
from lensdff.shared.messages import CLOUD_VOXEL_M, RetrievalRule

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
        # Tuned by grasp success in simulation as the paper did for CLIP (lensdff tune tau).
        # Chosen by measurement: docs/experiments/2026-12-13-distill-minilm-tau.md.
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
    prune_radius_m: float = PRUNE_RADIUS_M
    prune_min_neighbours: int = PRUNE_MIN_NEIGHBOURS
    mode: Mode = "lensdff"
    # Demo retrieval (`retrieval.retrieve`): "validated" ranks by the demos' validation
    # tallies where `lensdff tune demos` made them (the paper's rule otherwise), "language"
    # is the paper's rule always. Each tally is shrunk towards the pooled rate by this many grasps.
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
        """Cosine between the demo and test directions (c in docs/method.md's
        a^2 + b^2 - 2abc with unit directions): s for branch "own", 1 for "fused" and
        "demo", None for "raw"."""
        if self.demo.direction is None or self.test.direction is None:
            return None
        return cosine(self.demo.direction, self.test.direction)


# ---- validation helpers -----------------------------------------------------------------
def language_vector(value: object, name: str, dim: int | None = None) -> np.ndarray:
    """A language feature (D,) float32: finite, non-zero, of dimension `dim` if given;
    BadRequestError naming `name` otherwise."""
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


def cosine(a: np.ndarray, b: np.ndarray) -> float:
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

    Why blocks: one big matvec wakes every OpenBLAS thread, single-threaded blocks do not;
    float16 blocks are converted into one reused float32 buffer instead of an N x D copy.
    Chosen by measurement: docs/experiments/2026-12-13-distill-blocked-matvec.md.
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
    features = as_matrix(features, name)
    if features.shape[0] == 0:
        raise BadRequestError(f"{name} is empty (no points)")
    language = language_vector(language, "language feature", features.shape[1])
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
    check_deadline("before aligning the fields")
    if not np.isfinite(tau) or not -1.0 <= tau <= 1.0:
        raise BadRequestError(f"tau must be a cosine in [-1, 1], got {tau}")
    demo = check_cloud(demo, "demo cloud")
    test = check_cloud(test, "test cloud")
    if demo.dim != test.dim:
        raise BadRequestError(
            f"demo features have dimension {demo.dim} but test features {test.dim} "
            "(were they made by different vision-language backends?)"
        )
    demo_language = language_vector(demo_language, "demo language feature", demo.dim)
    test_language = language_vector(test_language, "test language feature", test.dim)
    s = cosine(demo_language, test_language)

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
    """Rank-one field: scalars (N,) of Eq. 1 on `direction` (D,), features None."""
    return FeatureField(
        points=cloud.points_world,
        normals=cloud.normals_world,
        scalars=enhance(cloud.features, direction, name),
        direction=direction,
    )


def _dense_field(cloud: Cloud) -> FeatureField:
    """Dense field (mode `none`): the raw vision features (N, D), as float32."""
    return FeatureField(
        points=cloud.points_world, normals=cloud.normals_world, features=cloud.features
    )


# ---- view fusion with this configuration --------------------------------------------------
def fuse_demo_views(
    views: Sequence[Cloud], config: DistillConfig, voxel_m: float | None = None
) -> Cloud:
    """A demo's views fused as the store keeps them: pruned across views, downsampled at
    `voxel_m` (None: the configuration's `voxel_m`)."""
    return fuse_views(
        views,
        voxel_m=voxel_m if voxel_m is not None else config.voxel_m,
        prune=config.prune,
        prune_radius_m=config.prune_radius_m,
        prune_min_neighbours=config.prune_min_neighbours,
    )


def fuse_test_views(
    views: Sequence[Cloud], config: DistillConfig, voxel_m: float | None = None
) -> Cloud:
    """A test object's views fused for alignment: pruned across views when there are
    several, downsampled at `voxel_m` (None: every point kept)."""
    return fuse_views(
        views,
        voxel_m=voxel_m,
        prune=len(views) > 1 and config.prune,
        prune_radius_m=config.prune_radius_m,
        prune_min_neighbours=config.prune_min_neighbours,
    )
