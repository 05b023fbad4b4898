"""Distillation math: Eq. 1-3 against hand-computed values, modes, fusion, retrieval."""

from __future__ import annotations

import math

import numpy as np
import pytest
from lensdff.distill.domain import MINILM_BACKEND, MODES, DistillConfig, align, enhance
from lensdff.distill.retrieval import retrieve
from lensdff.distill.views import Cloud, fuse_views, voxel_downsample
from lensdff.shared.errors import BadRequestError, NotFoundError


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def make_cloud(points, features) -> Cloud:
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    features = np.asarray(features, dtype=np.float32)
    n = len(points)
    normals = np.tile(np.array([0, 0, 1], np.float32), (n, 1))
    colors = np.full((n, 3), 100, np.uint8)
    return Cloud(points, normals, colors, features.reshape(n, features.shape[-1]))


# ---- Eq. 1 ------------------------------------------------------------------------------
def test_enhance_matches_hand_computed_eq1():
    language = np.array([2.0, 0.0, 0.0], np.float32)  # ||f_lan||^2 = 4
    features = np.array([[1.0, 5.0, -3.0], [-2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    # <f, l> / |l|^2 = 2/4, -4/4, 0/4
    expected = [sigmoid(0.5), sigmoid(-1.0), 0.5]
    np.testing.assert_allclose(enhance(features, language), expected, rtol=1e-6)


def test_enhance_non_unit_language_and_dense_feature():
    language = np.array([1.0, 1.0], np.float32)  # |l|^2 = 2
    features = np.array([[3.0, 1.0]], np.float32)  # <f, l> = 4 -> 2
    scalars = enhance(features, language)
    assert scalars.dtype == np.float32 and scalars.shape == (1,)
    assert scalars[0] == pytest.approx(sigmoid(2.0), rel=1e-6)
    # Eq. 1's aligned feature: sigmoid(...) * f_lan
    pair = align(
        make_cloud([[0, 0, 0]], features), language, make_cloud([[0, 0, 0]], features), language,
        "lensdff", 0.63,
    )  # fmt: skip
    np.testing.assert_allclose(
        pair.demo.dense_features(), [[sigmoid(2.0), sigmoid(2.0)]], rtol=1e-6
    )


def test_enhance_accepts_float16_features_and_is_stable_for_large_projections():
    language = np.array([1.0, 0.0], np.float32)
    features = np.array([[200.0, 0.0], [-200.0, 0.0]], np.float16)
    np.testing.assert_allclose(enhance(features, language), [1.0, 0.0], atol=1e-30)


@pytest.mark.parametrize(
    "features, language, message",
    [
        (np.zeros((0, 3), np.float32), np.ones(3, np.float32), "empty"),
        (np.ones((2, 3), np.float32), np.ones(4, np.float32), "dimension 4"),
        (np.ones((2, 3), np.float32), np.zeros(3, np.float32), "zero vector"),
        (np.array([[1, np.nan, 0]], np.float32), np.ones(3, np.float32), "NaN"),
        (np.array([[np.inf, 0, 0]], np.float32), np.array([0, 1, 0], np.float32), "NaN"),
        (np.ones((2, 3), np.float32), np.array([1, np.inf, 0], np.float32), "NaN"),
        (np.ones(3, np.float32), np.ones(3, np.float32), "shape"),
    ],
)
def test_enhance_rejects_bad_input(features, language, message):
    with pytest.raises(BadRequestError, match=message):
        enhance(features, language)


# ---- Eq. 2-3 ----------------------------------------------------------------------------
FEATURES = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], np.float32)
DEMO = make_cloud(np.zeros((3, 3)), FEATURES)
TEST = make_cloud(np.ones((3, 3)), FEATURES[::-1].copy())


def test_s_at_or_above_tau_keeps_each_side_on_its_own_prompt():
    demo_language = np.array([1.0, 0.0], np.float32)
    test_language = np.array([3.0, 4.0], np.float32) / 5  # s = cos = 0.6
    pair = align(DEMO, demo_language, TEST, test_language, "lensdff", tau=0.6)
    assert pair.s == pytest.approx(0.6, abs=1e-7)
    assert pair.branch == "own" and pair.mode == "lensdff" and pair.tau == 0.6
    np.testing.assert_array_equal(pair.demo.direction, demo_language)
    np.testing.assert_array_equal(pair.test.direction, test_language)
    # demo: <f, (1,0)>/1 = 1, 0, 1; test rows (1,1), (0,1), (1,0): 1.4, 0.8, 0.6
    np.testing.assert_allclose(pair.demo.scalars, [sigmoid(1), 0.5, sigmoid(1)], rtol=1e-6)
    np.testing.assert_allclose(
        pair.test.scalars, [sigmoid(1.4), sigmoid(0.8), sigmoid(0.6)], rtol=1e-6
    )
    assert pair.direction_cosine == pytest.approx(0.6, abs=1e-6)
    assert pair.demo.features is None and pair.demo.rank_one


def test_s_below_tau_projects_both_sides_on_the_mean_language_feature():
    demo_language = np.array([1.0, 0.0], np.float32)
    test_language = np.array([0.0, 1.0], np.float32)  # s = 0
    pair = align(DEMO, demo_language, TEST, test_language, "lensdff", tau=0.63)
    assert pair.s == pytest.approx(0.0, abs=1e-7)
    assert pair.branch == "fused"
    fused = np.array([0.5, 0.5], np.float32)  # Eq. 2: (f_demo + f_test) / 2, |.|^2 = 0.5
    np.testing.assert_array_equal(pair.demo.direction, fused)
    np.testing.assert_array_equal(pair.test.direction, fused)
    # demo rows (1,0), (0,1), (1,1): <f, m>/0.5 = 1, 1, 2; test rows reversed: 2, 1, 1
    np.testing.assert_allclose(pair.demo.scalars, [sigmoid(1), sigmoid(1), sigmoid(2)], rtol=1e-6)
    np.testing.assert_allclose(pair.test.scalars, [sigmoid(2), sigmoid(1), sigmoid(1)], rtol=1e-6)
    assert pair.direction_cosine == pytest.approx(1.0)
    np.testing.assert_allclose(pair.test.dense_features()[0], sigmoid(2) * fused, rtol=1e-6)


def test_s_just_below_tau_takes_the_fused_branch():
    demo_language = np.array([1.0, 0.0], np.float32)
    test_language = np.array([3.0, 4.0], np.float32) / 5
    assert align(DEMO, demo_language, TEST, test_language, "lensdff", 0.6001).branch == "fused"


def test_enhance_mode_projects_both_sides_on_the_demo_prompt_and_none_keeps_raw_features():
    demo_language = np.array([1.0, 0.0], np.float32)
    test_language = np.array([0.0, 1.0], np.float32)
    for tau in (-1.0, 0.63, 1.0):  # tau plays no part: no test-time alignment
        enhanced = align(DEMO, demo_language, TEST, test_language, "enhance", tau=tau)
        assert enhanced.branch == "demo" and enhanced.direction_cosine == pytest.approx(1.0)
        np.testing.assert_array_equal(enhanced.test.direction, demo_language)
        np.testing.assert_array_equal(enhanced.demo.direction, demo_language)
    # The test cloud's features projected on the demo prompt, not on its own.
    expected = [sigmoid(float(x)) for x in TEST.features @ demo_language]
    np.testing.assert_allclose(enhanced.test.scalars, expected, rtol=1e-6)
    raw = align(DEMO, demo_language, TEST, test_language, "none", tau=0.63)
    assert raw.branch == "raw" and not raw.demo.rank_one and raw.direction_cosine is None
    np.testing.assert_array_equal(raw.test.dense_features(), TEST.features)
    assert raw.demo.dim == 2


@pytest.mark.parametrize("mode", MODES)
def test_fields_keep_points_and_normals(mode):
    pair = align(DEMO, np.array([1.0, 0]), TEST, np.array([0.0, 1]), mode, 0.63)
    np.testing.assert_array_equal(pair.test.points, TEST.points_world)
    np.testing.assert_array_equal(pair.demo.normals, DEMO.normals_world)
    assert pair.demo.dense_features().shape == (3, 2)


def test_align_rejects_bad_input():
    lang = np.array([1.0, 0.0], np.float32)
    with pytest.raises(BadRequestError, match="unknown distill mode"):
        align(DEMO, lang, TEST, lang, "sparsedff", 0.63)
    with pytest.raises(BadRequestError, match="tau"):
        align(DEMO, lang, TEST, lang, "lensdff", float("nan"))
    wide = make_cloud(np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(BadRequestError, match="dimension"):
        align(DEMO, lang, wide, np.ones(3), "lensdff", 0.63)
    with pytest.raises(BadRequestError, match="opposite"):
        align(DEMO, lang, TEST, -lang, "lensdff", 0.63)
    with pytest.raises(BadRequestError, match="zero vector"):
        align(DEMO, np.zeros(2), TEST, lang, "none", 0.63)
    bad = make_cloud(np.zeros((1, 3)), [[np.nan, 0.0]])
    for mode in MODES:
        with pytest.raises(BadRequestError, match="NaN"):
            align(DEMO, lang, bad, lang, mode, 0.63)


def test_config_tau_per_backend():
    config = DistillConfig()
    assert config.tau_for("clip") == 0.63
    assert 0 < config.tau_for(MINILM_BACKEND) < 1
    with pytest.raises(BadRequestError, match="no tau configured"):
        config.tau_for("dino")


# ---- fusion -----------------------------------------------------------------------------
def test_fuse_concatenates_views_and_records_view_index():
    a = make_cloud([[0, 0, 0], [0.01, 0, 0]], [[1, 0], [0, 1]])
    b = make_cloud([[0, 0.5, 0]], [[1, 1]])
    empty = make_cloud(np.zeros((0, 3)), np.zeros((0, 2)))
    fused = fuse_views([a, empty, b])
    assert fused.num_points == 3 and fused.dim == 2
    np.testing.assert_array_equal(fused.view_index, [0, 0, 2])
    np.testing.assert_array_equal(fused.features[2], [1, 1])  # raw, not renormalised


def test_prune_drops_points_no_other_view_supports():
    a = make_cloud([[0, 0, 0], [1, 0, 0]], [[1, 0], [1, 0]])  # (1,0,0): seen by view 0 only
    b = make_cloud([[0.003, 0, 0], [0, 1, 0]], [[0, 1], [0, 1]])  # (0,1,0): view 1 only
    fused = fuse_views([a, b], prune=True, prune_radius_m=0.005)
    np.testing.assert_allclose(fused.points_world, [[0, 0, 0], [0.003, 0, 0]])
    # A single view has no other view to agree with: pruning leaves it alone.
    assert fuse_views([a], prune=True).num_points == 2
    with pytest.raises(BadRequestError, match="removed every point"):
        fuse_views([a, make_cloud([[5, 5, 5]], [[1, 0]])], prune=True)


def test_voxel_downsampling_averages_and_renormalises():
    a = make_cloud([[0.001, 0.001, 0.001], [0.05, 0, 0]], [[1, 0], [0, 2]])
    b = make_cloud([[0.002, 0.002, 0.002], [0.003, 0.001, 0.001]], [[0, 1], [0, 1]])
    fused = fuse_views([a, b], voxel_m=0.01)
    assert fused.num_points == 2
    order = np.argsort(fused.points_world[:, 0])
    np.testing.assert_allclose(fused.points_world[order[0]], [0.002, 0.004 / 3, 0.004 / 3])
    mean = np.array([1, 2]) / 3  # mean of (1,0), (0,1), (0,1), renormalised
    np.testing.assert_allclose(fused.features[order[0]], mean / np.linalg.norm(mean), rtol=1e-6)
    np.testing.assert_allclose(fused.features[order[1]], [0, 1])
    np.testing.assert_array_equal(fused.view_index[order], [1, 0])  # majority view
    np.testing.assert_allclose(np.linalg.norm(fused.normals_world, axis=1), 1, rtol=1e-6)
    assert fused.colors_rgb.dtype == np.uint8 and fused.features.dtype == np.float32


def test_voxel_downsample_of_spread_points_keeps_them_all():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[np.arange(5)] * 3), -1).reshape(-1, 3) * 0.01 + 0.0005
    cloud = make_cloud(grid, rng.normal(size=(len(grid), 4)))
    down = voxel_downsample(cloud, 0.01)
    assert down.num_points == len(grid)


def test_fuse_rejects_bad_views():
    good = make_cloud([[0, 0, 0]], [[1, 0]])
    with pytest.raises(BadRequestError, match="no views"):
        fuse_views([])
    with pytest.raises(BadRequestError, match="all 1 views are empty"):
        fuse_views([make_cloud(np.zeros((0, 3)), np.zeros((0, 2)))])
    with pytest.raises(BadRequestError, match="different feature dimensions"):
        fuse_views([good, make_cloud([[0, 0, 0]], [[1, 0, 0]])])
    with pytest.raises(BadRequestError, match="voxel_m"):
        fuse_views([good], voxel_m=0.0)
    with pytest.raises(BadRequestError, match="view 1 features have NaN"):
        fuse_views([good, make_cloud([[0, 0, 0]], [[np.inf, 0]])])
    short = Cloud(good.points_world, good.normals_world[:0], good.colors_rgb, good.features)
    with pytest.raises(BadRequestError, match="view 0 has 1 points"):
        fuse_views([short])
    float_colors = Cloud(good.points_world, good.normals_world, np.zeros((1, 3)), good.features)
    with pytest.raises(BadRequestError, match="uint8"):
        fuse_views([float_colors])


# ---- retrieval --------------------------------------------------------------------------
def test_retrieve_ranks_every_candidate_by_cosine():
    test_language = np.array([1.0, 0.0], np.float32)
    candidates = [
        ("mug-a", np.array([1.0, 1.0], np.float32)),  # cos = 0.7071
        ("mug-b", np.array([3.0, 0.1], np.float32)),  # cos = 0.99944
        ("can-c", np.array([-1.0, 0.2], np.float32)),  # cos = -0.9806
    ]
    result = retrieve(candidates, test_language)
    assert result.best == "mug-b"
    assert [r.demo_id for r in result.ranking] == ["mug-b", "mug-a", "can-c"]
    expected = [3 / math.hypot(3, 0.1), 1 / math.sqrt(2), -1 / math.hypot(1, 0.2)]
    np.testing.assert_allclose([r.score for r in result.ranking], expected, rtol=1e-6)


def test_retrieve_without_candidates_is_not_found():
    with pytest.raises(NotFoundError):
        retrieve([], np.ones(2, np.float32))
    with pytest.raises(BadRequestError, match="grasp feature of demo 'x'"):
        retrieve([("x", np.ones(3, np.float32))], np.ones(2, np.float32))


def test_enhance_of_a_large_float16_cloud_matches_float64_reference():
    rng = np.random.default_rng(3)
    features = rng.normal(size=(1000, 16)).astype(np.float16)  # several 256-row blocks
    language = rng.normal(size=16).astype(np.float32)
    projection = features.astype(np.float64) @ language / (language.astype(np.float64) ** 2).sum()
    np.testing.assert_allclose(
        enhance(features, language), 1 / (1 + np.exp(-projection)), rtol=1e-5
    )


def test_validated_retrieval_ranks_by_shrunk_success_then_cosine():
    test_language = np.array([1.0, 0.0], np.float32)
    candidates = [
        ("close", np.array([1.0, 0.0], np.float32)),  # cos 1
        ("far", np.array([0.0, 1.0], np.float32)),  # cos 0
        ("unscored", np.array([1.0, 1.0], np.float32)),  # cos 0.707
    ]
    validation = {"close": (2, 20), "far": (14, 20), "elsewhere": (50, 50)}
    result = retrieve(candidates, test_language, validation, prior_grasps=10)
    pooled = 16 / 40  # only the candidates' tallies pool ("elsewhere" is no candidate)
    by_id = {r.demo_id: r.validated for r in result.ranking}
    assert by_id["far"] == pytest.approx((14 + 10 * pooled) / 30)
    assert by_id["close"] == pytest.approx((2 + 10 * pooled) / 30)
    assert by_id["unscored"] == pytest.approx(pooled)  # no tally: the pooled rate
    assert [r.demo_id for r in result.ranking] == ["far", "unscored", "close"]
    # Equal tallies fall back to the paper's cosine order.
    tied = retrieve(candidates, test_language, {"close": (5, 10), "far": (5, 10)})
    assert tied.best == "close"


def test_validated_retrieval_without_tallies_is_the_papers_rule():
    test_language = np.array([1.0, 0.0], np.float32)
    candidates = [("a", np.array([0.2, 1.0], np.float32)), ("b", np.array([1.0, 0.1], np.float32))]
    for validation in (None, {}, {"other-demo": (9, 10)}):
        result = retrieve(candidates, test_language, validation)
        assert result.best == "b" and all(r.validated is None for r in result.ranking)
    with pytest.raises(BadRequestError, match="prior_grasps"):
        retrieve(candidates, test_language, {"a": (1, 2)}, prior_grasps=0)
