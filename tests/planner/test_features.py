"""Hand-point features: weights, gradients, the rank-one path against the dense one."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lensdff.shared.errors import BadRequestError
from lensdff.shared.grasping.features import (
    FeatureConfig,
    FeatureField,
    FieldReader,
    background_weight,
    grasp_points_world,
    hand_point_features,
    hand_point_scalars,
    inverse_distance_weights,
    mean_grasp_feature,
    weighted_scalars,
)

D = 16


def rank_one_field(count: int = 400, seed: int = 0) -> FeatureField:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.05, 0.05, (count, 3)).astype(np.float32)
    direction = rng.normal(size=D).astype(np.float32)
    scalars = (0.5 + 4.0 * points[:, 2]).astype(np.float32)  # height-based
    return FeatureField(points, scalars=scalars, direction=direction)


def queries(count: int = 50, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.07, 0.07, (2, count, 3)).astype(np.float32)


@pytest.mark.parametrize("background", [None, 0.02])
def test_weights_sum_to_one_with_the_background_share(background) -> None:
    field = rank_one_field()
    config = FeatureConfig(k=8, background_distance_m=background)
    reader = FieldReader(field, config)
    query = torch.from_numpy(queries())
    weights = reader.weights(query, reader.gather_points(reader.neighbours(query)))
    assert weights.shape == (2, 50, 8) and torch.all(weights > 0)
    total = weights.sum(-1) + (0.0 if background is None else background_weight(weights))
    torch.testing.assert_close(total, torch.ones(2, 50))
    if background is None:
        torch.testing.assert_close(weights.sum(-1), torch.ones(2, 50))
    else:
        assert torch.all(background_weight(weights) > 0.0)


def test_neighbours_are_the_nearest_points() -> None:
    field = rank_one_field()
    reader = FieldReader(field, FeatureConfig(k=5))
    query = torch.from_numpy(queries())
    index = reader.neighbours(query).numpy()
    distance = np.linalg.norm(queries()[..., None, :] - field.points[None, None], axis=-1)
    expected = np.sort(np.argsort(distance, axis=-1)[..., :5], axis=-1)
    np.testing.assert_array_equal(np.sort(index, axis=-1), expected)


def test_rank_one_path_equals_the_dense_path_on_rank_one_data() -> None:
    field = rank_one_field()
    dense = FeatureField(field.points, features=field.dense_features())
    for config in (FeatureConfig(), FeatureConfig(background_distance_m=None, k=3)):
        scalars = hand_point_scalars(field, queries(), config)
        features = hand_point_features(dense, queries(), config)
        assert scalars.shape == (2, 50) and features.shape == (2, 50, D)
        np.testing.assert_allclose(
            scalars[..., None] * field.direction, features, rtol=1e-5, atol=1e-6
        )


def test_fused_scalar_gradient_matches_autograd() -> None:
    field = rank_one_field()
    config = FeatureConfig(k=6)
    reader = FieldReader(field, config, dtype=torch.float64)
    query = torch.from_numpy(queries().astype(np.float64)).requires_grad_(True)
    index = reader.neighbours(query)
    points, scalars = reader.gather_points(index), reader.gather_scalars(index)
    assert torch.autograd.gradcheck(
        lambda q: weighted_scalars(q, points, scalars, config), (query,), atol=1e-6
    )
    fused = weighted_scalars(query, points, scalars, config)
    plain = (inverse_distance_weights(query, points, config) * scalars).sum(-1)
    torch.testing.assert_close(fused, plain)
    (grad_fused,) = torch.autograd.grad(fused.sum(), query)
    (grad_plain,) = torch.autograd.grad(plain.sum(), query)
    torch.testing.assert_close(grad_fused, grad_plain)
    assert grad_fused.abs().sum() > 0


def test_features_fade_away_from_the_cloud_with_a_background() -> None:
    field = FeatureField(np.zeros((1, 3)), scalars=np.ones(1), direction=np.ones(D))
    near, far = np.array([[[0.0, 0.0, 0.005]]]), np.array([[[0.0, 0.0, 0.2]]])
    assert hand_point_scalars(field, near)[0, 0] > 0.7
    assert hand_point_scalars(field, far)[0, 0] < 0.1
    paper = FeatureConfig(background_distance_m=None)
    assert hand_point_scalars(field, far, paper)[0, 0] == pytest.approx(1.0)


def test_mean_grasp_feature_reads_along_the_direction() -> None:
    field = rank_one_field()
    T = np.eye(4)
    T[:3, 3] = [-0.02, 0.0, -0.05]
    mean = mean_grasp_feature(field, T, np.zeros(15), num_points=64)
    assert mean.shape == (D,)
    cosine = mean @ field.direction / np.linalg.norm(mean) / np.linalg.norm(field.direction)
    assert cosine == pytest.approx(1.0, abs=1e-5)
    assert grasp_points_world(T, np.zeros(15), 64).shape == (64, 3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((0, 3)), "scalars": np.zeros(0), "direction": np.ones(4)}, "empty"),
        ({"points": np.zeros((5, 2)), "features": np.ones((5, 4))}, r"\(N, 3\)"),
        ({"points": np.zeros((5, 3))}, "needs scalars"),
        ({"points": np.zeros((5, 3)), "scalars": np.zeros(5)}, "both scalars and direction"),
        ({"points": np.zeros((5, 3)), "scalars": np.zeros(4), "direction": np.ones(3)}, "(5,)"),
        ({"points": np.zeros((5, 3)), "features": np.ones((4, 8))}, "features"),
        (
            {
                "points": np.zeros((5, 3)),
                "scalars": np.zeros(5),
                "direction": np.ones(3),
                "features": np.ones((5, 4)),
            },
            "D=4",
        ),
        ({"points": np.full((5, 3), np.nan), "features": np.ones((5, 4))}, "NaN"),
        (
            {"points": np.zeros((5, 3)), "normals": np.ones((4, 3)), "features": np.ones((5, 2))},
            "normals",
        ),
    ],
)
def test_malformed_fields_are_bad_requests(kwargs, match) -> None:
    with pytest.raises(BadRequestError, match=match):
        FeatureField(**kwargs)
