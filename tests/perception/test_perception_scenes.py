"""Prompted segmentation with the shipped embedded backend on held-out rendered scenes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from lensdff.app.bench import layout_seed
from lensdff.app.plan import TEST_SCENES
from lensdff.perception.config import DEFAULT_THRESHOLDS
from lensdff.perception.embedded import load_embedded_backend
from lensdff.perception.evaluation import SegmentSelection, evaluate_perception
from lensdff.perception.segment import segment
from lensdff.perception.select import library_category_check
from lensdff.perception.tunables import DEFAULT_CONFIG
from lensdff.shared.sim.camera import render_ground_truth_mask, render_observation, test_views
from lensdff.shared.sim.scene import build_world, direct_client, make_scene


@pytest.fixture(scope="module")
def backend():  # type: ignore[no-untyped-def]
    return load_embedded_backend()


@pytest.fixture(scope="module")
def category_check(backend):  # type: ignore[no-untyped-def]
    return library_category_check(backend)


def _view(seed: int, target: str, objects: list[str] | None = None):  # type: ignore[no-untyped-def]
    scene = make_scene(seed, objects, n_objects=3)
    with direct_client() as client_id:
        build_world(scene, client_id)
        T_world_camera = test_views(scene, target)[0]
        view = render_observation(client_id, T_world_camera)
        truth = render_ground_truth_mask(client_id, T_world_camera).mask(target)
    return scene, view, truth


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / np.logical_or(a, b).sum())


@pytest.mark.parametrize("checked", [False, True], ids=["threshold", "category-check"])
def test_an_object_split_at_a_depth_jump_is_merged_back(backend, category_check, checked) -> None:  # type: ignore[no-untyped-def]
    # Seed 1: the teddy bear's head hides part of its body; clustering splits it in four.
    # Its parts all look like a teddy bear, so the category check merges them too.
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
        category_check=category_check if checked else None,
    )
    assert _iou(found.mask, truth) >= 0.5


def test_named_objects_are_found_in_held_out_views(backend) -> None:  # type: ignore[no-untyped-def]
    def the_category(seed, scene, target, category, colour):  # type: ignore[no-untyped-def]
        return {"named": [f"the {category}"]}

    evaluation = evaluate_perception(
        backend,
        (3, 4, 5),
        selection=SegmentSelection(threshold=DEFAULT_THRESHOLDS["embedded"], voxel_size_m=0.003),
        prompts=the_category,
        show_progress=False,
    )
    trials = evaluation.of("named")
    hits, total = sum(t.hit for t in trials), len(trials)
    for trial in trials:
        if not trial.not_found:
            assert trial.feature_shape == (trial.n_points, backend.feature_dim)
    assert total >= 6 and hits / total >= 0.75


def test_the_category_check_refuses_absent_objects_and_keeps_present_ones(
    backend, category_check
) -> None:  # type: ignore[no-untyped-def]
    """Prompts naming an object the scene lacks: the cosine threshold alone accepts many
    (the best cluster always resembles something); the library category check, on by
    default for the embedded backend, refuses most, and finds every present object the
    threshold alone finds."""
    check = category_check

    def present_and_absent(seed, scene, target, category, colour):  # type: ignore[no-untyped-def]
        in_scene = {item.category for item in scene.objects}
        absent = [f"the {name}" for name in check.names if name not in in_scene][seed % 3 :: 3]
        return {"named": [f"the {category}"], "absent": absent}

    present_hits, absent_accepted = {}, {}
    for mode, checked in (("off", None), ("on", check)):
        evaluation = evaluate_perception(
            backend,
            (3, 4, 5),
            selection=SegmentSelection(
                threshold=DEFAULT_THRESHOLDS["embedded"], category_check=checked
            ),
            prompts=present_and_absent,
            show_progress=False,
        )
        present_hits[mode] = sum(t.hit for t in evaluation.of("named"))
        absent_accepted[mode] = sum(t.hit for t in evaluation.of("absent"))
        absent_total = len(evaluation.of("absent"))
        for trial in evaluation.trials:
            if checked is not None and trial.looks_like is not None:
                assert trial.looks_like in check.names
    assert present_hits["on"] == present_hits["off"] >= 6
    assert absent_accepted["on"] <= 0.6 * absent_accepted["off"]
    assert absent_accepted["on"] / absent_total <= 0.3


def test_a_neighbour_of_another_category_is_not_merged_in(backend, category_check) -> None:  # type: ignore[no-untyped-def]
    # The benchmark's second layout of its first scene: the soup can stands against the
    # sugar box, which scores well enough for "the soup can" to pass the merge ratio.
    _, view, truth = _view(2100, "soup can", ["soup can", "sugar box", "plum"])
    arrays = (view.rgb, view.depth_m, view.K, view.T_world_camera)
    feature = backend.encode_text(["the soup can"])[0]
    threshold = DEFAULT_THRESHOLDS["embedded"]
    merged = segment(*arrays, feature, backend, threshold=threshold)
    assert _iou(merged.mask, truth) < 0.5  # the box swallowed the can
    checked = segment(
        *arrays,
        feature,
        backend,
        threshold=threshold,
        category_check=category_check,
    )
    assert _iou(checked.mask, truth) >= 0.9


def test_a_screwdriver_split_at_its_shaft_is_joined_back(backend, category_check) -> None:  # type: ignore[no-untyped-def]
    # Scene 2002's layout 80 (not a benchmark layout): clustering cuts the thin shaft from
    # the handle, 9-13 mm apart on the voxel grid. The shaft alone wins "the screwdriver";
    # the handle alone does not look like one, so only its nearness in 3D joins it.
    _, view, truth = _view(10002, "screwdriver", ["potted meat can", "screwdriver", "teddy bear"])
    arrays = (view.rgb, view.depth_m, view.K, view.T_world_camera)
    feature = backend.encode_text(["the screwdriver"])[0]
    threshold = DEFAULT_THRESHOLDS["embedded"]
    unjoined = replace(DEFAULT_CONFIG, join_gap_m=0.0)
    shaft = segment(
        *arrays,
        feature,
        backend,
        config=unjoined,
        threshold=threshold,
        category_check=category_check,
    )
    assert _iou(shaft.mask, truth) < 0.5
    whole = segment(*arrays, feature, backend, threshold=threshold, category_check=category_check)
    assert _iou(whole.mask, truth) >= 0.9


def _other_objects_share(scene, view, mask: np.ndarray, target: str) -> float:  # type: ignore[no-untyped-def]
    """The largest fraction of `mask` that another object of `scene` covers."""
    with direct_client() as client_id:
        build_world(scene, client_id)
        labels = render_ground_truth_mask(client_id, view.T_world_camera)
    others = [labels.mask(o.name) for o in scene.objects if o.name != target]
    return max(float((mask & other).sum() / mask.sum()) for other in others)


def test_a_touching_neighbour_of_another_category_stays_out(backend, category_check) -> None:  # type: ignore[no-untyped-def]
    # Held-out seed 20: the potted meat can touches the spatula in the image and scores
    # more than 0.6 of it for "the spatula"; it agrees a little with the prompt (above the
    # check's 0.03) but looks most like a potted meat can, so it is not merged in.
    scene, view, truth = _view(20, "spatula")
    arrays = (view.rgb, view.depth_m, view.K, view.T_world_camera)
    feature = backend.encode_text(["the spatula"])[0]
    threshold = DEFAULT_THRESHOLDS["embedded"]
    lenient = replace(DEFAULT_CONFIG, merge_same_category=False)
    merged = segment(
        *arrays,
        feature,
        backend,
        config=lenient,
        threshold=threshold,
        category_check=category_check,
    )
    assert _other_objects_share(scene, view, merged.mask, "spatula") > 0.3
    found = segment(*arrays, feature, backend, threshold=threshold, category_check=category_check)
    assert _other_objects_share(scene, view, found.mask, "spatula") < 0.02
    assert _iou(found.mask, truth) >= 0.9


def test_the_winner_must_look_like_the_named_category_not_only_score_best(
    backend, category_check
) -> None:  # type: ignore[no-untyped-def]
    # Held-out seed 76: for "the handle of the spatula" another object scores best, but
    # the spatula agrees with the prompt's category far more; by the score alone the
    # wrong object wins.
    _, view, truth = _view(76, "spatula")
    arrays = (view.rgb, view.depth_m, view.K, view.T_world_camera)
    feature = backend.encode_text(["the handle of the spatula"])[0]
    threshold = DEFAULT_THRESHOLDS["embedded"]
    by_score = replace(DEFAULT_CONFIG, select_agreement_ratio=0.0)
    wrong = segment(
        *arrays,
        feature,
        backend,
        config=by_score,
        threshold=threshold,
        category_check=category_check,
    )
    assert _iou(wrong.mask, truth) < 0.1
    found = segment(*arrays, feature, backend, threshold=threshold, category_check=category_check)
    assert _iou(found.mask, truth) >= 0.9


def test_a_part_prompts_cloud_is_the_part_not_the_whole_object(backend, category_check) -> None:  # type: ignore[no-untyped-def]
    # Test layout 312 of the drill's scene: clustering splits the drill at depth jumps.
    # For "the handle of the drill" the handle's piece wins; the body's pieces score well
    # enough to join it by their score, unless the prompt is taken as naming a part.
    scene_plan = next(s for s in TEST_SCENES if "drill" in s.objects)
    _, view, truth = _view(layout_seed(scene_plan, 312), "drill", scene_plan.objects)
    arrays = (view.rgb, view.depth_m, view.K, view.T_world_camera)
    feature = backend.encode_text(["the handle of the drill"])[0]
    threshold = DEFAULT_THRESHOLDS["embedded"]
    whole = segment(*arrays, feature, backend, threshold=threshold, category_check=category_check)
    assert _iou(whole.mask, truth) >= 0.9
    part = segment(
        *arrays,
        feature,
        backend,
        threshold=threshold,
        category_check=category_check,
        part_prompt=True,
    )
    assert (part.mask & truth).sum() >= 0.95 * part.mask.sum()  # all of it on the drill
    assert part.mask.sum() < 0.5 * truth.sum()
    assert not (part.mask & ~whole.mask).any()  # one of the pieces the whole is made of
