"""Prompted segmentation on real PyBullet renders: candidates, back-projection, scoring, errors.

Scoring uses `ColourBackend`, a small backend written here that honours the vision-language
contract with per-pixel colour features (a soft palette histogram), so which candidate wins
depends on what the pixels show, as with a learned backend.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cache

import numpy as np
import pytest
from lensdff.perception.backend import DenseFeatures, VisionLanguageBackend, normalize
from lensdff.perception.geometric import (
    SEGMENTERS,
    Candidate,
    GeometricSegmenter,
    RGBDView,
    flying_pixels,
    make_segmenter,
    ransac_plane,
    validate_view,
)
from lensdff.perception.segment import segment
from lensdff.perception.select import CategoryCheck, choose_winner, merge_parts
from lensdff.perception.tunables import DEFAULT_CONFIG, SegmentConfig
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.geometry import backproject
from lensdff.shared.messages import Observation, Scene
from lensdff.shared.sim import (
    GroundTruthMask,
    build_world,
    default_library,
    direct_client,
    make_scene,
    render_ground_truth_mask,
    render_observation,
    test_views,
)

# Scenes the candidate test renders (deterministic); two views each.
SCENE_SEEDS = (1000, 1002, 1003, 1004, 1006, 1007)
VISIBLE_PX = 300  # an object with fewer ground-truth pixels counts as not visible


# ---- a test backend: colour features ------------------------------------------------------
PALETTE_RGB = np.array(
    [
        (220, 30, 30),  # red
        (30, 200, 30),  # green
        (30, 30, 220),  # blue
        (230, 220, 40),  # yellow
        (240, 240, 240),  # white
        (120, 120, 120),  # grey
        (200, 170, 130),  # wood (the table)
        (20, 20, 20),  # black
        (230, 120, 30),  # orange
        (200, 60, 200),  # magenta
    ],
    dtype=np.float32,
)
PALETTE_NAMES = (
    "red",
    "green",
    "blue",
    "yellow",
    "white",
    "grey",
    "wood",
    "black",
    "orange",
    "pink",
)


def colour_features(rgb: np.ndarray) -> np.ndarray:
    """`(..., 3) uint8` -> `(..., 10)` float32 unit soft palette memberships."""
    distance2 = ((rgb[..., None, :].astype(np.float32) - PALETTE_RGB) ** 2).sum(axis=-1)
    weights = np.exp(-(distance2 - distance2.min(axis=-1, keepdims=True)) / (2 * 40.0**2))
    return normalize(weights)


@dataclass
class ColourBackend:
    """A `VisionLanguageBackend` whose pixel features are colours and whose text is a colour."""

    name: str = "test-colour"
    feature_dim: int = len(PALETTE_NAMES)
    device: str = "cpu"
    stride: int = 2
    crops: int = 0  # how many crops were encoded

    def encode_text(self, prompts: list[str]) -> np.ndarray:
        out = np.zeros((len(prompts), self.feature_dim), dtype=np.float32)
        for i, prompt in enumerate(prompts):
            for k, colour in enumerate(PALETTE_NAMES):
                if colour in prompt:
                    out[i, k] = 1.0
        return normalize(out)

    def encode_image(self, rgb: np.ndarray) -> DenseFeatures:
        return self.encode_crop(rgb, (0, 0, rgb.shape[1], rgb.shape[0]))

    def encode_crop(self, rgb: np.ndarray, box_xyxy: tuple[int, int, int, int]) -> DenseFeatures:
        self.crops += 1
        x0, y0, x1, y1 = box_xyxy
        crop = rgb[y0 : y1 : self.stride, x0 : x1 : self.stride]
        return DenseFeatures(
            colour_features(crop), x0=x0, y0=y0, scale_x=self.stride, scale_y=self.stride
        )


# ---- rendered views ------------------------------------------------------------------------
@dataclass(frozen=True)
class RenderedView:
    scene: Scene
    observation: Observation
    truth: GroundTruthMask

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        o = self.observation
        return o.rgb, o.depth_m, o.K, o.T_world_camera

    @property
    def view(self) -> RGBDView:
        return validate_view(*self.arrays)

    def visible(self) -> list[str]:
        return [n for n in self.truth.object_names if self.truth.mask(n).sum() >= VISIBLE_PX]


@cache
def rendered(seed: int, view_index: int) -> RenderedView:
    scene = make_scene(seed=seed)
    with direct_client() as client:
        build_world(scene, client)
        T_world_camera = test_views(scene)[view_index]
        observation = render_observation(client, T_world_camera)
        truth = render_ground_truth_mask(client, T_world_camera)
    return RenderedView(scene, observation, truth)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def best_iou(candidates: list[Candidate], truth: np.ndarray) -> float:
    return max((iou(c.mask, truth) for c in candidates), default=0.0)


def prompt_from_truth(rendered_view: RenderedView, name: str, backend: ColourBackend) -> np.ndarray:
    """The backend's pooled feature of an object's true pixels (a "visual prompt")."""
    return normalize(
        colour_features(rendered_view.observation.rgb[rendered_view.truth.mask(name)]).mean(0)
    )


# ---- back-projection -------------------------------------------------------------------------
def test_backproject_inverts_the_pinhole_projection() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 2.0, size=(48, 64)).astype(np.float32)
    depth[5, 7] = 0.0
    depth[6, 8] = np.nan
    K = np.array([[80.0, 0, 31.5], [0, 82.0, 23.5], [0, 0, 1]])
    angle = 0.7
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    T[:3, 3] = [0.1, -0.2, 0.5]
    points_world, uv = backproject(depth, K, T)
    assert points_world.dtype == np.float32 and uv.dtype == np.int32
    assert len(points_world) == depth.size - 2  # the zero and the NaN pixel are dropped
    points_camera = (points_world - T[:3, 3]) @ T[:3, :3]
    projected = points_camera @ K.T
    np.testing.assert_allclose(projected[:, :2] / projected[:, 2:], uv, atol=1e-3)
    np.testing.assert_allclose(points_camera[:, 2], depth[uv[:, 1], uv[:, 0]], rtol=1e-5)


def test_backprojected_object_pixels_lie_on_the_object() -> None:
    """Points of an object's true pixels, moved into its frame, fall inside its box."""
    view = rendered(1002, 0)
    library = default_library()
    for item in view.scene.objects:
        mask = view.truth.mask(item.name)
        depth = np.where(mask, view.observation.depth_m, 0.0).astype(np.float32)
        points_world, _ = backproject(depth, view.observation.K, view.observation.T_world_camera)
        points_object = (points_world - item.T_world_object[:3, 3]) @ item.T_world_object[:3, :3]
        low, high = library.build(item.category, item.seed).bounds_m
        margin_m = 0.003
        inside = np.all(
            (points_object >= low - margin_m) & (points_object <= high + margin_m), axis=1
        )
        assert inside.mean() > 0.99, (item.name, inside.mean())


# ---- candidates --------------------------------------------------------------------------
def test_candidates_match_every_visible_object_in_most_views() -> None:
    segmenter = GeometricSegmenter()
    views_all_matched, ious = 0, []
    n_views = 0
    for seed in SCENE_SEEDS:
        for view_index in (0, 1):
            view = rendered(seed, view_index)
            candidates = segmenter.candidates(view.view, {})
            scores = [best_iou(candidates, view.truth.mask(n)) for n in view.visible()]
            ious.extend(scores)
            views_all_matched += all(s >= 0.5 for s in scores)
            n_views += 1
    assert views_all_matched >= 0.8 * n_views, (views_all_matched, n_views)
    assert np.median(ious) >= 0.9, ious


def test_candidate_fields_are_consistent() -> None:
    view = rendered(1003, 0)
    for candidate in GeometricSegmenter().candidates(view.view, {}):
        x0, y0, x1, y1 = candidate.bbox_xyxy
        vs, us = np.nonzero(candidate.mask)
        assert (x0, y0, x1, y1) == (us.min(), vs.min(), us.max() + 1, vs.max() + 1)
        assert candidate.mask[candidate.uv[:, 1], candidate.uv[:, 0]].all()
        assert len(candidate.uv) == len(candidate.points_world)
        assert len(candidate.uv) >= 0.9 * candidate.mask.sum()


def test_no_table_top_points_in_the_candidates() -> None:
    view = rendered(1004, 0)
    for candidate in GeometricSegmenter().candidates(view.view, {}):
        assert candidate.points_world[:, 2].min() > view.scene.table_height_m


def test_depth_dropouts_inside_an_object_are_filled_in_the_mask() -> None:
    view = rendered(1003, 0)
    name = max(view.visible(), key=lambda n: view.truth.mask(n).sum())
    truth = view.truth.mask(name)
    vs, us = np.nonzero(truth)
    v, u = int(np.median(vs)), int(np.median(us))
    assert truth[v - 3 : v + 4, u - 3 : u + 4].all()
    depth = view.observation.depth_m.copy()
    depth[v - 3 : v + 4, u - 3 : u + 4] = 0.0  # a 49-pixel hole with no return
    candidates = GeometricSegmenter().candidates(
        validate_view(
            view.observation.rgb, depth, view.observation.K, view.observation.T_world_camera
        ),
        {},
    )
    mine = max(candidates, key=lambda c: iou(c.mask, truth))
    assert mine.mask[v - 3 : v + 4, u - 3 : u + 4].all()  # filled in the image
    hole = (np.abs(mine.uv[:, 0] - u) <= 3) & (np.abs(mine.uv[:, 1] - v) <= 3)
    assert not hole.any()  # but no invented 3D points
    unfilled = GeometricSegmenter(replace(DEFAULT_CONFIG, max_hole_px=0)).candidates(
        validate_view(
            view.observation.rgb, depth, view.observation.K, view.observation.T_world_camera
        ),
        {},
    )
    assert not max(unfilled, key=lambda c: iou(c.mask, truth)).mask[v, u]


def test_flying_pixels_are_found_and_kept_out_of_masks() -> None:
    depth = np.full((5, 7), 1.0, dtype=np.float32)
    depth[:, 4:] = 0.5  # an occluding edge
    depth[2, 3] = 0.75  # a mixed pixel half way between
    flying = flying_pixels(depth, 0.02)
    assert flying[2, 3] and flying.sum() == 1

    # A curtain of mixed pixels along an object's left silhouette, 2.1 cm behind its edge
    # (a sensor's edge artefact): without the filter they join the object's cluster.
    view = rendered(1003, 0)
    truth = view.truth.mask("water bottle")
    depth = view.observation.depth_m.copy()
    curtain = []
    for v in np.nonzero(truth.any(axis=1))[0]:
        u = int(np.nonzero(truth[v])[0].min())
        if u >= 2 and depth[v, u - 2] - depth[v, u] > 0.045:
            depth[v, u - 1] = depth[v, u] + 0.021
            curtain.append((v, u - 1))
    assert len(curtain) > 50
    noisy = validate_view(
        view.observation.rgb, depth, view.observation.K, view.observation.T_world_camera
    )

    def in_masks(config: SegmentConfig) -> int:
        masks = [c.mask for c in GeometricSegmenter(config).candidates(noisy, {})]
        return sum(any(m[v, u] for m in masks) for v, u in curtain)

    assert in_masks(DEFAULT_CONFIG) == 0
    assert in_masks(replace(DEFAULT_CONFIG, flying_jump_m=np.inf)) > 0.5 * len(curtain)


def test_ransac_finds_the_plane_among_outliers_and_always_the_same() -> None:
    rng = np.random.default_rng(3)
    normal = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    in_plane = np.cross(normal, np.eye(3))[:2]  # two directions in the plane
    table = rng.uniform(-0.4, 0.4, (600, 2)) @ in_plane + 0.7 * normal
    table += rng.normal(0.0, 0.001, (600, 1)) * normal
    clutter = rng.uniform(-0.4, 0.4, (400, 3)) + 0.8 * normal  # objects, walls, noise
    points = rng.permutation(np.concatenate([table, clutter]))

    fits = [ransac_plane(points, 0.005, 150, np.random.default_rng(0)) for _ in range(5)]

    model, inliers = fits[0]
    assert abs(abs(model[:3] @ normal) - 1.0) < 1e-3  # the table's normal, either sign
    assert abs(abs(model[3]) - 0.7) < 0.003
    on_table = np.abs(points @ normal - 0.7) < 0.004
    assert np.isin(np.flatnonzero(on_table), inliers).mean() > 0.95
    for other_model, other_inliers in fits[1:]:  # seeded: one answer, not one per call
        assert np.array_equal(other_model, model) and np.array_equal(other_inliers, inliers)


def test_ransac_skips_repeated_and_collinear_triples() -> None:
    line = np.linspace(0.0, 1.0, 50)[:, None] * np.array([[1.0, 0.0, 0.0]])
    plane = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    points = np.concatenate([line, plane])  # most triples are degenerate

    model, inliers = ransac_plane(points, 1e-6, 400, np.random.default_rng(0))

    assert np.allclose(np.abs(model), [0.0, 0.0, 1.0, 0.0])
    assert len(inliers) == len(points)  # the line lies in that plane too


def test_a_bare_table_has_no_candidate() -> None:
    depth = np.full((120, 160), 0.8, dtype=np.float32)  # looking straight down at a plane
    rgb = np.full((120, 160, 3), 180, dtype=np.uint8)
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    assert GeometricSegmenter().candidates(validate_view(rgb, depth, K, np.eye(4)), {}) == []
    backend = ColourBackend()
    with pytest.raises(NotFoundError, match="no candidate") as caught:
        segment(rgb, depth, K, np.eye(4), backend.encode_text(["red"])[0], backend)
    assert caught.value.details["scores"] == []


# ---- scoring -----------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1000, 1006])
def test_segment_returns_the_prompted_object(seed: int) -> None:
    view = rendered(seed, 0)
    backend = ColourBackend()
    for name in view.visible():
        result = segment(*view.arrays, prompt_from_truth(view, name, backend), backend)
        assert iou(result.mask, view.truth.mask(name)) >= 0.5, name
        assert result.score == max(result.scores) and result.score == result.scores[result.index]


def test_segment_output_cloud() -> None:
    view = rendered(1002, 0)
    backend = ColourBackend()
    name = view.visible()[0]
    result = segment(*view.arrays, prompt_from_truth(view, name, backend), backend)
    n = len(result.points_world)
    assert n > 100
    assert result.points_world.dtype == np.float32 and result.points_world.shape == (n, 3)
    assert result.normals_world.shape == (n, 3) and result.colors_rgb.shape == (n, 3)
    assert result.colors_rgb.dtype == np.uint8
    assert result.features.shape == (n, backend.feature_dim)
    assert result.features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(result.features, axis=1), 1.0, atol=1e-4)
    np.testing.assert_array_equal(
        result.colors_rgb, view.observation.rgb[result.uv[:, 1], result.uv[:, 0]]
    )
    # Normals: unit, facing the camera.
    np.testing.assert_allclose(np.linalg.norm(result.normals_world, axis=1), 1.0, atol=1e-4)
    to_camera = view.observation.T_world_camera[:3, 3] - result.points_world
    assert ((result.normals_world * to_camera).sum(axis=1) > 0).all()
    for stage in ("backproject", "plane", "cluster", "masks", "encode", "pool", "normals"):
        assert result.timings_s[stage] >= 0.0
    assert (
        result.timings_s["total"]
        >= sum(v for k, v in result.timings_s.items() if k != "total") - 1e-3
    )


def test_normals_of_a_box_top_point_up() -> None:
    view = rendered(1002, 0)  # holds a cracker box standing on the table
    name = next(n for n in view.visible() if "box" in n)
    backend = ColourBackend()
    result = segment(*view.arrays, prompt_from_truth(view, name, backend), backend)
    z = result.points_world[:, 2]
    top = z > z.max() - 0.003
    assert top.sum() > 50
    up = result.normals_world[top][:, 2]
    assert np.median(up) > 0.95  # the top face's normal is +z, not the viewing direction


def test_voxel_downsampling_keeps_the_cloud_consistent() -> None:
    view = rendered(1004, 0)
    backend = ColourBackend()
    prompt = prompt_from_truth(view, view.visible()[0], backend)
    full = segment(*view.arrays, prompt, backend)
    small = segment(*view.arrays, prompt, backend, voxel_size_m=0.01)
    n = len(small.points_world)
    assert 10 < n < len(full.points_world) / 4
    for array in (small.normals_world, small.colors_rgb, small.features, small.uv):
        assert len(array) == n
    np.testing.assert_allclose(np.linalg.norm(small.features, axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(small.normals_world, axis=1), 1.0, atol=1e-4)
    assert (small.points_world.min(0) >= full.points_world.min(0) - 1e-6).all()
    assert (small.points_world.max(0) <= full.points_world.max(0) + 1e-6).all()
    # Each output point is near the full-resolution points it stands for.
    gaps = np.linalg.norm(small.points_world[:, None] - full.points_world[None, ::20], axis=2).min(
        1
    )
    assert np.median(gaps) < 0.01
    np.testing.assert_array_equal(small.mask, full.mask)


def test_below_threshold_is_not_found_with_the_scores() -> None:
    view = rendered(1000, 0)
    backend = ColourBackend()
    prompt = prompt_from_truth(view, view.visible()[0], backend)
    found = segment(*view.arrays, prompt, backend)
    with pytest.raises(NotFoundError, match="below the threshold") as caught:
        segment(*view.arrays, prompt, backend, threshold=found.score + 0.01)
    details = caught.value.details
    assert details["best_score"] == pytest.approx(found.score)
    assert details["scores"] == pytest.approx(list(found.scores))
    assert caught.value.code == "not_found"


def test_a_colour_prompt_picks_the_object_of_that_colour() -> None:
    view = rendered(1000, 0)  # frying pan, gum package, mustard bottle: blue, green, red
    backend = ColourBackend()
    colours = {name: view.observation.rgb[view.truth.mask(name)].mean(0) for name in view.visible()}
    for name, mean_rgb in colours.items():
        colour = PALETTE_NAMES[int(np.argmax(colour_features(mean_rgb.astype(np.uint8))))]
        prompt = backend.encode_text([f"the {colour} object"])[0]
        result = segment(*view.arrays, prompt, backend, threshold=0.5)
        assert iou(result.mask, view.truth.mask(name)) >= 0.5, (name, colour, result.scores)


def test_the_category_check_refuses_a_winner_that_looks_like_another_category() -> None:
    view = rendered(1000, 0)  # frying pan, gum package, mustard bottle: blue, green, red
    backend = ColourBackend()
    check = CategoryCheck(
        names=PALETTE_NAMES,
        captions=backend.encode_text(list(PALETTE_NAMES)),
        text_temperature=0.1,
        vision_temperature=0.04,
        min_agreement=0.03,
    )
    colours = {
        name: PALETTE_NAMES[int(np.argmax(colour_features(rgb.astype(np.uint8))))]
        for name in view.visible()
        for rgb in [view.observation.rgb[view.truth.mask(name)].mean(0)]
    }
    name, colour = next(iter(colours.items()))
    present = backend.encode_text([f"the {colour} object"])[0]
    found = segment(*view.arrays, present, backend, threshold=0.5, category_check=check)
    assert iou(found.mask, view.truth.mask(name)) >= 0.5
    # A colour no object has: at threshold 0 some object still wins on cosine.
    missing = next(c for c in ("pink", "white", "yellow", "black") if c not in colours.values())
    absent = backend.encode_text([f"the {missing} object"])[0]
    segment(*view.arrays, absent, backend, threshold=0.0)
    with pytest.raises(NotFoundError, match="looks like a") as caught:
        segment(*view.arrays, absent, backend, threshold=0.0, category_check=check)
    details = caught.value.details
    assert details["looks_like"] in colours.values()
    assert details["category_agreement"] < check.min_agreement
    assert details["best_score"] == pytest.approx(max(details["scores"]))


def test_a_category_check_needs_one_caption_per_name() -> None:
    with pytest.raises(ValueError, match="one row per name"):
        CategoryCheck(("mug", "bowl"), np.eye(3, 4), 0.1, 0.04, 0.03)


# ---- the segmenter registry --------------------------------------------------------------------
class TruthSegmenter:
    """A stand-in for a SAM-family segmenter: proposes the simulator's own object masks."""

    name = "truth"

    def __init__(self, truth: GroundTruthMask) -> None:
        self.truth = truth

    def candidates(self, view: RGBDView, timings_s: dict[str, float]) -> list[Candidate]:
        points_world, uv = backproject(view.depth_m, view.K, view.T_world_camera)
        out = []
        for name in self.truth.object_names:
            mask = self.truth.mask(name)
            rows = mask[uv[:, 1], uv[:, 0]]
            vs, us = np.nonzero(mask)
            box = (int(us.min()), int(vs.min()), int(us.max()) + 1, int(vs.max()) + 1)
            out.append(Candidate(mask, box, uv[rows], points_world[rows]))
        return out


def test_a_registered_segmenter_is_used_by_name(monkeypatch: pytest.MonkeyPatch) -> None:
    view = rendered(1006, 0)
    monkeypatch.setitem(SEGMENTERS, "truth", lambda config: TruthSegmenter(view.truth))
    backend = ColourBackend()
    name = view.visible()[-1]
    result = segment(
        *view.arrays, prompt_from_truth(view, name, backend), backend, segmenter="truth"
    )
    np.testing.assert_array_equal(result.mask, view.truth.mask(name))
    assert len(result.scores) == len(view.truth.object_names)
    assert isinstance(make_segmenter("geometric"), GeometricSegmenter)
    with pytest.raises(BadRequestError, match="unknown segmenter 'sam9'"):
        make_segmenter("sam9")


# ---- bad input -----------------------------------------------------------------------------
def _good() -> dict[str, np.ndarray]:
    depth = np.full((60, 80), 0.8, dtype=np.float32)
    depth[20:40, 30:50] = 0.7
    return {
        "rgb": np.zeros((60, 80, 3), dtype=np.uint8),
        "depth_m": depth,
        "K": np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]]),
        "T_world_camera": np.eye(4),
    }


def _not_rigid() -> np.ndarray:
    T = np.eye(4)
    T[0, 0] = 2.0
    return T


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("depth_m", np.zeros((0, 0), dtype=np.float32), "empty"),
        ("depth_m", np.full((60, 81), 0.8, dtype=np.float32), "but rgb is"),
        ("depth_m", np.full((60, 80, 1), 0.8, dtype=np.float32), r"\(H, W\) float"),
        ("depth_m", np.full((60, 80), np.nan, dtype=np.float32), "no valid pixel"),
        ("depth_m", np.zeros((60, 80), dtype=np.float32), "no valid pixel"),
        ("depth_m", np.full((60, 80), -1.0, dtype=np.float32), "negative"),
        ("rgb", np.zeros((60, 80, 3), dtype=np.float32), r"\(H, W, 3\) uint8"),
        ("rgb", np.zeros((60, 80), dtype=np.uint8), r"\(H, W, 3\) uint8"),
        ("K", np.eye(4), r"finite \(3, 3\)"),
        ("K", np.array([[0.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]]), "pinhole"),
        ("K", np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 2]]), "pinhole"),
        ("T_world_camera", _not_rigid(), "orthonormal"),
        ("T_world_camera", np.eye(3), r"finite \(4, 4\)"),
    ],
)
def test_bad_views_are_bad_requests(field: str, value: np.ndarray, message: str) -> None:
    arrays = _good()
    arrays[field] = value
    backend = ColourBackend()
    with pytest.raises(BadRequestError, match=message):
        segment(**arrays, prompt_feature=backend.encode_text(["red"])[0], backend=backend)
    assert backend.crops == 0


@pytest.mark.parametrize(
    ("prompt", "message"),
    [
        (np.zeros(0, dtype=np.float32), "non-empty"),
        (np.ones(3, dtype=np.float32), "has 3 dims"),
        (np.zeros(len(PALETTE_NAMES), dtype=np.float32), "non-zero"),
        (np.ones((2, len(PALETTE_NAMES)), dtype=np.float32), "non-empty"),
    ],
)
def test_bad_prompt_features_are_bad_requests(prompt: np.ndarray, message: str) -> None:
    with pytest.raises(BadRequestError, match=message):
        segment(**_good(), prompt_feature=prompt, backend=ColourBackend())


def test_bad_voxel_size_is_a_bad_request() -> None:
    backend = ColourBackend()
    with pytest.raises(BadRequestError, match="voxel_size_m"):
        segment(
            **_good(),
            prompt_feature=backend.encode_text(["red"])[0],
            backend=backend,
            voxel_size_m=-0.01,
        )


def test_the_colour_backend_honours_the_contract() -> None:
    assert isinstance(ColourBackend(), VisionLanguageBackend)


def _piece(columns: slice, x0_m: float, length_m: float = 0.02) -> Candidate:
    """A 10-row image strip over `columns` whose points run along world x from x0_m."""
    mask = np.zeros((40, 80), dtype=bool)
    mask[10:20, columns] = True
    vs, us = np.nonzero(mask)
    points = np.stack(
        [
            x0_m + length_m * (us - us.min()) / max(1, us.max() - us.min()),
            0.001 * vs,
            0.05 + 0 * vs,
        ],
        axis=1,
    )
    box = (int(us.min()), int(vs.min()), int(us.max()) + 1, int(vs.max()) + 1)
    return Candidate(mask, box, np.stack([us, vs], axis=1).astype(np.int32), points)


def test_a_touching_piece_near_in_3d_joins_whatever_it_scores() -> None:
    winner = _piece(slice(10, 20), 0.0)
    near = _piece(slice(20, 30), 0.02 + 0.008)  # 8 mm past the winner's end
    far = _piece(slice(20, 30), 0.02 + 0.05)  # touches in the image, 5 cm behind in 3D
    apart = _piece(slice(50, 60), 0.02 + 0.008)  # near in 3D, away in the image
    candidates, scores = [winner, near, far, apart], [0.5, 0.0, 0.0, 0.0]
    assert DEFAULT_CONFIG.join_gap_m > 0.008
    assert merge_parts(candidates, scores, 0, 0.1, DEFAULT_CONFIG) == [0, 1]
    # Transitively: a piece near the joined one, not the winner, joins too.
    chained = _piece(slice(30, 40), 0.02 + 0.008 + 0.02 + 0.008)
    assert merge_parts([winner, near, chained], [0.5, 0.0, 0.0], 0, 0.1, DEFAULT_CONFIG) == [
        0,
        1,
        2,
    ]
    off = replace(DEFAULT_CONFIG, join_gap_m=0.0)
    assert merge_parts(candidates, scores, 0, 0.1, off) == [0]
    # A far piece still joins by its score (an occlusion split), as before.
    assert merge_parts(candidates, [0.5, 0.0, 0.4, 0.0], 0, 0.1, off) == [0, 2]


def test_a_piece_joined_by_nearness_does_not_extend_the_score_rule() -> None:
    winner = _piece(slice(10, 20), 0.0)
    near = _piece(slice(20, 30), 0.02 + 0.008)
    # Scores well but is another object: touches only the near piece, 5 cm behind it.
    beyond = _piece(slice(30, 40), 0.1)
    assert merge_parts([winner, near, beyond], [0.5, 0.0, 0.45], 0, 0.1, DEFAULT_CONFIG) == [0, 1]
    # Touching the winner itself, the same score joins it.
    beside = _piece(slice(0, 10), 0.1)
    assert merge_parts([winner, near, beside], [0.5, 0.0, 0.45], 0, 0.1, DEFAULT_CONFIG) == [
        0,
        1,
        2,
    ]


def test_the_winner_is_the_best_score_among_those_that_look_like_the_prompt() -> None:
    check = CategoryCheck(
        names=("dustpan", "drill"),
        captions=np.eye(2, 4, dtype=np.float32),
        text_temperature=0.1,
        vision_temperature=0.04,
        min_agreement=0.03,
    )
    scores = [0.30, 0.28, 0.10]  # a drill scores best for "the handle of the dustpan"
    agreements = [0.05, 0.80, 0.90]  # the last is below the threshold: not a contender
    assert choose_winner(scores, agreements, 0.15, DEFAULT_CONFIG, check) == 1
    assert choose_winner(scores, agreements, 0.15, DEFAULT_CONFIG, None) == 0
    by_score = replace(DEFAULT_CONFIG, select_agreement_ratio=0.0)
    assert choose_winner(scores, agreements, 0.15, by_score, check) == 0
    # Close agreements (two mugs of different colours): the score decides.
    assert choose_winner(scores, [0.70, 0.80, 0.0], 0.15, DEFAULT_CONFIG, check) == 0
    # Nothing agrees enough: the best score, for the check to refuse.
    assert choose_winner(scores, [0.01, 0.02, 0.9], 0.15, DEFAULT_CONFIG, check) == 0


def test_a_prompt_names_a_part_by_a_library_part_name_and_of() -> None:
    from lensdff.perception.select import library_part_names, names_a_part

    parts = library_part_names()
    assert {"handle", "headband", "ear cups", "body"} <= parts
    assert names_a_part("the handle of the drill", parts)
    assert names_a_part("The  Ear Cups of the headphones", parts)
    # Objects named with "of", and parts of nothing.
    for prompt in (
        "a bottle of mustard",
        "a box of biscuits",
        "the headphones",
        "the handlebar of a bike",
    ):
        assert not names_a_part(prompt, parts), prompt
