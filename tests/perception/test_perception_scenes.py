"""Prompted segmentation with the shipped embedded backend on held-out rendered scenes."""

from __future__ import annotations

import numpy as np
import pytest
from lensdff.perception.config import DEFAULT_THRESHOLDS
from lensdff.perception.embedded import load_embedded_backend
from lensdff.perception.segment import segment
from lensdff.shared.errors import NotFoundError
from lensdff.shared.sim.camera import render_ground_truth_mask, render_observation, test_views
from lensdff.shared.sim.scene import build_world, direct_client, make_scene


@pytest.fixture(scope="module")
def backend():  # type: ignore[no-untyped-def]
    return load_embedded_backend()


def _view(seed: int, target: str):  # type: ignore[no-untyped-def]
    scene = make_scene(seed, n_objects=3)
    with direct_client() as client_id:
        build_world(scene, client_id)
        T_world_camera = test_views(scene, target)[0]
        view = render_observation(client_id, T_world_camera)
        truth = render_ground_truth_mask(client_id, T_world_camera).mask(target)
    return scene, view, truth


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / np.logical_or(a, b).sum())


def test_an_object_split_at_a_depth_jump_is_merged_back(backend) -> None:  # type: ignore[no-untyped-def]
    # Seed 1: the teddy bear's head hides part of its body; clustering splits it in four.
    _, view, truth = _view(1, "teddy bear")
    feature = backend.encode_text(["the teddy bear"])[0]
    found = segment(
        view.rgb,
        view.depth_m,
        view.K,
        view.T_world_camera,
        feature,
        backend,
        threshold=DEFAULT_THRESHOLDS["embedded"],
    )
    assert _iou(found.mask, truth) >= 0.5


def test_named_objects_are_found_in_held_out_views(backend) -> None:  # type: ignore[no-untyped-def]
    hits, total = 0, 0
    for seed in (3, 4, 5):
        scene = make_scene(seed, n_objects=3)
        for target in scene.objects:
            _, view, truth = _view(seed, target.name)
            if truth.sum() < 300:
                continue
            feature = backend.encode_text([f"the {target.category}"])[0]
            total += 1
            try:
                found = segment(
                    view.rgb,
                    view.depth_m,
                    view.K,
                    view.T_world_camera,
                    feature,
                    backend,
                    threshold=DEFAULT_THRESHOLDS["embedded"],
                    voxel_size_m=0.003,
                )
            except NotFoundError:
                continue
            hits += _iou(found.mask, truth) >= 0.5
            assert found.features.shape == (len(found.points_world), backend.feature_dim)
    assert total >= 6 and hits / total >= 0.75
