"""The embedded vision-language backend: contract, crop placement, weights errors, skill."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from lensdff.perception.backend import VisionLanguageBackend
from lensdff.perception.embedded import (
    DEFAULT_WEIGHTS_PATH,
    EmbeddedBackend,
    EncoderArchitecture,
    WeightsError,
    load_embedded_backend,
    read_weights,
    square_crop_region,
)
from lensdff.perception.evaluation import (
    HELD_OUT_PARAPHRASES,
    TRAINING_SEED_MIN,
    evaluate_perception,
    held_out_prompts,
)
from lensdff.perception.training.captions import build_caption_bank
from lensdff.shared.errors import BadRequestError, LensdffError, UnavailableError
from lensdff.shared.sim import (
    build_world,
    direct_client,
    make_scene,
    render_observation,
    test_views,
)
from lensdff.shared.sim.objects import normalise_name

D = 384


class CountingTextModel:
    """Wraps the MiniLM model and counts the sentences it is asked to encode."""

    def __init__(self, model) -> None:
        self.model = model
        self.sentences = 0

    def encode(self, sentences, **kwargs):
        self.sentences += len(sentences)
        return self.model.encode(sentences, **kwargs)


@pytest.fixture(scope="module")
def backend() -> EmbeddedBackend:
    return load_embedded_backend()


@pytest.fixture(scope="module")
def view_rgb() -> np.ndarray:
    """A held-out 640x480 wrist view of a mug, a soup can and a hammer: (480, 640, 3) uint8."""
    scene = make_scene(3, ["mug", "soup can", "hammer"])
    with direct_client() as client_id:
        build_world(scene, client_id)
        return render_observation(client_id, test_views(scene, "mug")[0]).rgb


def test_backend_follows_the_contract(backend: EmbeddedBackend) -> None:
    assert isinstance(backend, VisionLanguageBackend)
    assert re.fullmatch(r"embedded-minilm-v1@[0-9a-f]{8}", backend.name)
    assert backend.feature_dim == D
    assert backend.device == "cpu"


def test_text_features_are_unit_vectors_and_cached(backend: EmbeddedBackend) -> None:
    counting = CountingTextModel(backend._text_model)
    fresh = EmbeddedBackend(backend._encoder, counting)
    first = fresh.encode_text(["a red mug", "the handle of a hammer", "a red mug"])
    assert first.shape == (3, D) and first.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(first, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(first[0], first[2])
    assert counting.sentences == 2  # the repeated prompt was encoded once
    again = fresh.encode_text(["the handle of a hammer"])
    assert counting.sentences == 2  # ... and later calls hit the cache
    np.testing.assert_array_equal(again[0], first[1])
    assert float(first[0] @ first[1]) < 0.9  # different captions, different directions


def test_bad_prompts_are_refused(backend: EmbeddedBackend) -> None:
    with pytest.raises(BadRequestError, match="empty"):
        backend.encode_text(["  "])
    with pytest.raises(BadRequestError, match="list"):
        backend.encode_text("a mug")  # type: ignore[arg-type]


def test_crop_features_shape_dtype_norm(backend: EmbeddedBackend, view_rgb: np.ndarray) -> None:
    features = backend.encode_crop(view_rgb, (250, 150, 390, 330))
    g = EncoderArchitecture().grid_px
    assert features.grid.shape == (g, g, D) and features.grid.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(features.grid, axis=2), 1.0, atol=1e-4)
    # the box is squared about its centre: 180 px tall, so 180 px wide from x = 230
    assert (features.x0, features.y0) == (230.0, 150.0)
    assert features.scale_x == features.scale_y == pytest.approx(180 / g)
    image = backend.encode_image(view_rgb)
    assert image.grid.shape == (60, 80, D) and image.scale_x == pytest.approx(8.0)
    np.testing.assert_allclose(np.linalg.norm(image.grid, axis=2), 1.0, atol=1e-4)


def test_crop_features_follow_the_pixels(backend: EmbeddedBackend, view_rgb: np.ndarray) -> None:
    """Moving image and box together moves the features with them, in image coordinates."""
    box = (200, 120, 360, 280)
    shift_u, shift_v = 40, -30
    shifted = np.zeros_like(view_rgb)
    shifted[: 480 + shift_v, shift_u:] = view_rgb[-shift_v:, : 640 - shift_u]
    moved_box = (box[0] + shift_u, box[1] + shift_v, box[2] + shift_u, box[3] + shift_v)
    here = backend.encode_crop(view_rgb, box)
    there = backend.encode_crop(shifted, moved_box)
    v, u = np.mgrid[130:270:7, 210:350:7]
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    np.testing.assert_allclose(here.sample(uv), there.sample(uv + [shift_u, shift_v]), atol=1e-4)
    # a pixel's feature is the grid cell it lies in, wherever the crop sits
    x0, y0, side = square_crop_region(box)
    cell = side / here.grid.shape[0]
    centre_uv = np.array([[x0 + 2.5 * cell - 0.5, y0 + 5.5 * cell - 0.5]])
    np.testing.assert_allclose(here.sample(centre_uv)[0], here.grid[5, 2], atol=1e-5)


def test_batched_crops_match_single_crops(backend: EmbeddedBackend, view_rgb: np.ndarray) -> None:
    boxes = [(250, 150, 390, 330), (10, 300, 90, 470)]
    batched = backend.encode_crops(view_rgb, boxes)
    for box, features in zip(boxes, batched, strict=True):
        np.testing.assert_allclose(
            features.grid, backend.encode_crop(view_rgb, box).grid, atol=1e-4
        )


@pytest.mark.parametrize(
    ("rgb", "box", "message"),
    [
        (np.zeros((48, 64, 3), np.float32), (0, 0, 10, 10), "uint8"),
        (np.zeros((48, 64), np.uint8), (0, 0, 10, 10), r"\(H, W, 3\)"),
        (np.zeros((48, 64, 3), np.uint8), (20, 20, 20, 30), "empty"),
        (np.zeros((48, 64, 3), np.uint8), (70, 0, 90, 10), "empty"),
        (np.zeros((48, 64, 3), np.uint8), (0, 0, 10), "4 numbers"),
    ],
)
def test_bad_crops_are_refused(backend: EmbeddedBackend, rgb, box, message) -> None:
    with pytest.raises(BadRequestError, match=message):
        backend.encode_crop(rgb, box)


# ---- weights file errors -------------------------------------------------------------------
def test_missing_weights_name_the_path(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.pt"
    with pytest.raises(WeightsError, match="nowhere.pt: file not found") as caught:
        load_embedded_backend(path)
    assert isinstance(caught.value, UnavailableError) and isinstance(caught.value, LensdffError)
    assert "lensdff-embedded-vision" in str(caught.value)  # says what was expected
    assert caught.value.details["path"] == str(path)


def test_corrupt_weights_name_the_path(tmp_path: Path) -> None:
    path = tmp_path / "corrupt.pt"
    path.write_bytes(DEFAULT_WEIGHTS_PATH.read_bytes()[:5000])  # a truncated copy
    with pytest.raises(WeightsError, match="corrupt.pt: not a readable torch file"):
        read_weights(path)
    path.write_bytes(b"these are not weights")
    with pytest.raises(WeightsError, match="not a readable torch file"):
        read_weights(path)


def test_foreign_or_mismatched_weights_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, path)
    with pytest.raises(WeightsError, match="wrong or no 'format'"):
        read_weights(path)
    payload = torch.load(DEFAULT_WEIGHTS_PATH, weights_only=True)
    payload["architecture"]["channels"] = [8, 8, 8, 8, 8]
    torch.save(payload, path)
    with pytest.raises(WeightsError, match="does not fit the architecture"):
        read_weights(path)
    payload = torch.load(DEFAULT_WEIGHTS_PATH, weights_only=True)
    payload["text_model"] = "openai/clip-vit-b-32"
    torch.save(payload, path)
    with pytest.raises(WeightsError, match="trained for text model"):
        read_weights(path)


def test_shipped_weights_are_small_and_complete() -> None:
    assert DEFAULT_WEIGHTS_PATH.stat().st_size <= 20e6
    _, metadata = read_weights(DEFAULT_WEIGHTS_PATH)
    assert metadata["architecture"] == EncoderArchitecture().to_dict()
    training = metadata["training"]
    low, high = training["scene_seeds"]
    assert low >= TRAINING_SEED_MIN and high >= low


# ---- captions ------------------------------------------------------------------------------
def test_held_out_paraphrases_never_appear_in_training() -> None:
    bank = build_caption_bank()
    training = {normalise_name(t) for t in bank.object_texts + bank.part_texts}
    for category in HELD_OUT_PARAPHRASES:
        for colour in ("red", "yellow", "blue"):
            for prompt in held_out_prompts(category, colour):
                assert normalise_name(prompt) not in training
    assert "a can of soup" in held_out_prompts("soup can", "red")
    assert "the yellow bottle" in held_out_prompts("mustard bottle", "yellow")
    assert not any("coffee cup" in t for t in training)


# ---- held-out skill of the shipped weights -------------------------------------------------
def test_shipped_weights_pick_the_named_object_and_its_handle(backend: EmbeddedBackend) -> None:
    """A small held-out check with the issue's thresholds (the model card has the full one)."""
    metrics = evaluate_perception(backend, [11, 12, 13], [50_101], show_progress=False).metrics()
    assert metrics["named_trials"] >= 12
    assert metrics["named_selection"] >= 0.9, metrics["failures"]
    assert metrics["paraphrase_selection"] >= 0.75, metrics["failures"]
    assert metrics["part_trials"] == 2
    assert metrics["part_handle"] >= 0.9
