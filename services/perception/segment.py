"""Prompted segmentation: which object in an RGB-D view the prompt names, and its 3D points.

`segment` runs named steps (docs/method.md, the segmentation steps and the selection):

1. `_validated` checks the view's arrays and the prompt feature (`geometric.validate_view`,
   `select.validate_prompt_feature`).
2. `_candidates`: the class-agnostic segmenter (`lensdff.perception.geometric`) proposes
   candidate objects from depth alone: table removal, clustering, masks.
3. `_crop_features`: each candidate's crop is encoded by the vision-language backend
   (`lensdff.perception.features`).
4. `_selected`: prompted selection (`lensdff.perception.select`): scores, the category
   check (for a prompt that names a trained category), the winner, the threshold
   (`NotFoundError` below it).
5. `_merged`: pieces of the winner's object that clustering split apart join it (the merge
   rules, the junction join); a merged object is re-encoded as one crop.
6. `_object_cloud`: the winner's points (voxel-downsampled on request), their features,
   normals and colours.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from lensdff.perception.backend import DenseFeatures, VisionLanguageBackend
from lensdff.perception.features import BBox, crop_box, encode_boxes
from lensdff.perception.geometric import (
    DEFAULT_SEGMENTER,
    Candidate,
    RGBDView,
    Segmenter,
    make_segmenter,
    normals_toward_camera,
    timed,
    validate_view,
    voxel_mean,
)
from lensdff.perception.select import (
    CategoryCheck,
    check_found,
    choose_winner,
    judge_candidates,
    merge_eligibility,
    merge_parts,
    score_candidates,
    union,
    validate_prompt_feature,
)
from lensdff.perception.tunables import DEFAULT_CONFIG, SegmentConfig
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.geometry import voxel_indices

log = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class _Selected:
    """The selection's outcome: every candidate's score, the winner's index, and which
    candidates may join it by their score (None: any)."""

    scores: list[float]
    best: int
    eligible: Callable[[int], bool] | None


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
    its score (`merge_same_category`); this only when the prompt names a category the
    vision model was trained on (`CategoryCheck.applies_to`), else the score and the
    threshold alone decide.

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
    view, prompt = _validated(
        rgb, depth_m, K, T_world_camera, prompt_feature, backend, voxel_size_m, timings_s
    )
    threshold = config.threshold if threshold is None else float(threshold)
    candidates = _candidates(view, segmenter, config, timings_s)
    dense_crops = _crop_features(view, candidates, backend, config, timings_s)
    selected = _selected(
        candidates, dense_crops, prompt, threshold, config, category_check, part_prompt, timings_s
    )
    winner, dense = _merged(
        view, candidates, dense_crops, selected, threshold, backend, config, timings_s
    )
    uv, points_world, features, normals_world = _object_cloud(
        view, winner, dense, voxel_size_m, config, timings_s
    )
    timings_s["total"] = time.perf_counter() - start
    log.debug(
        "segmented %d candidates, scores %s, timings %s",
        len(candidates),
        selected.scores,
        timings_s,
    )
    return Segmentation(
        mask=winner.mask,
        bbox_xyxy=winner.bbox_xyxy,
        uv=uv,
        points_world=np.ascontiguousarray(points_world, dtype=np.float32),
        normals_world=np.ascontiguousarray(normals_world, dtype=np.float32),
        colors_rgb=np.ascontiguousarray(view.rgb[uv[:, 1], uv[:, 0]], dtype=np.uint8),
        features=np.ascontiguousarray(features, dtype=np.float32),
        score=selected.scores[selected.best],
        scores=tuple(selected.scores),
        candidate_bboxes=tuple(c.bbox_xyxy for c in candidates),
        index=selected.best,
        timings_s=timings_s,
        voxel_size_m=voxel_size_m,
    )


def _validated(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    prompt_feature: np.ndarray,
    backend: VisionLanguageBackend,
    voxel_size_m: float | None,
    timings_s: dict[str, float],
) -> tuple[RGBDView, np.ndarray]:
    """The checked view and the prompt's unit `(D,)` feature; `BadRequestError` otherwise."""
    with timed(timings_s, "validate"):
        view = validate_view(rgb, depth_m, K, T_world_camera)
        prompt = validate_prompt_feature(prompt_feature, int(backend.feature_dim))
        if voxel_size_m is not None and not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
            raise BadRequestError(f"voxel_size_m must be positive or None, got {voxel_size_m}")
    return view, prompt


def _candidates(
    view: RGBDView,
    segmenter: str | Segmenter,
    config: SegmentConfig,
    timings_s: dict[str, float],
) -> list[Candidate]:
    """The segmenter's candidate objects; `NotFoundError` when there is none."""
    if isinstance(segmenter, str):
        segmenter = make_segmenter(segmenter, config)
    candidates = segmenter.candidates(view, timings_s)
    if not candidates:
        raise NotFoundError(
            "no candidate object in the view (nothing stands on the table)",
            details={"best_score": None, "scores": []},
        )
    return candidates


def _crop_features(
    view: RGBDView,
    candidates: list[Candidate],
    backend: VisionLanguageBackend,
    config: SegmentConfig,
    timings_s: dict[str, float],
) -> list[DenseFeatures]:
    """Each candidate's dense crop features (its box with the crop padding)."""
    height, width = view.shape
    boxes = [crop_box(c.bbox_xyxy, height, width, config) for c in candidates]
    with timed(timings_s, "encode"):
        return encode_boxes(backend, view.rgb, boxes)


def _selected(
    candidates: list[Candidate],
    dense_crops: list[DenseFeatures],
    prompt: np.ndarray,
    threshold: float,
    config: SegmentConfig,
    category_check: CategoryCheck | None,
    part_prompt: bool,
    timings_s: dict[str, float],
) -> _Selected:
    """Score the candidates, choose the winner, refuse it below the threshold or failing
    the category check (`NotFoundError`), and say who may join it by score. A prompt that
    names no trained category is not checked (`CategoryCheck.applies_to`)."""
    with timed(timings_s, "pool"):
        scores, pooled = score_candidates(candidates, dense_crops, prompt, config)
    if category_check is not None and not category_check.applies_to(prompt):
        category_check = None  # a category the model never saw: the score alone decides
    judged = judge_candidates(category_check, prompt, pooled)
    best = choose_winner(scores, [a for a, _ in judged], threshold, config, category_check)
    check_found(scores, judged, best, threshold, category_check)
    eligible = merge_eligibility(judged, prompt, category_check, config, part_prompt)
    return _Selected(scores=scores, best=best, eligible=eligible)


def _merged(
    view: RGBDView,
    candidates: list[Candidate],
    dense_crops: list[DenseFeatures],
    selected: _Selected,
    threshold: float,
    backend: VisionLanguageBackend,
    config: SegmentConfig,
    timings_s: dict[str, float],
) -> tuple[Candidate, DenseFeatures]:
    """The winner with the pieces that join it, and its dense crop features."""
    with timed(timings_s, "merge"):
        members = merge_parts(
            candidates, selected.scores, selected.best, threshold, config, selected.eligible
        )
    if len(members) == 1:
        return candidates[selected.best], dense_crops[selected.best]
    # One object over-segmented (a depth jump between a teddy's head and body): the parts
    # that join the winner are re-encoded as one.
    winner = union(candidates, members)
    height, width = view.shape
    with timed(timings_s, "encode"):
        dense = backend.encode_crop(view.rgb, crop_box(winner.bbox_xyxy, height, width, config))
    return winner, dense


def _object_cloud(
    view: RGBDView,
    winner: Candidate,
    dense: DenseFeatures,
    voxel_size_m: float | None,
    config: SegmentConfig,
    timings_s: dict[str, float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`uv (N, 2) int32`, `points_world (N, 3)`, `features (N, D)` raw per-pixel and
    `normals_world (N, 3)` of the winner; with `voxel_size_m`, one point per voxel (the
    mean point, the features of the voxel's first pixel)."""
    uv, points_world = winner.uv, winner.points_world
    if voxel_size_m is not None:
        # Downsample before reading features: one feature per voxel, at its first pixel.
        with timed(timings_s, "downsample"):
            inverse, first = voxel_indices(points_world, voxel_size_m)
            points_world = voxel_mean(points_world, inverse, len(first))
            uv = uv[first]
    with timed(timings_s, "features"):
        features = dense.sample(uv)  # (N, D) raw per-pixel features
    with timed(timings_s, "normals"):
        normals_world = normals_toward_camera(
            points_world, view.camera_position_world, config.normal_knn
        )
    return uv, points_world, features, normals_world
