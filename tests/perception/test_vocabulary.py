"""The trained vocabulary: it travels with the weights, and the category check applies to it only.

A prompt that names a category the vision model was trained on is checked as before; one
that names another category of the library (an untrained built-in, a user catalogue
object) is selected by its score and the threshold alone. With the trained categories
alone, or with an extra untrained one, selection of trained objects is what it was.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from lensdff.perception.backend import DenseFeatures, normalize
from lensdff.perception.clip import ClipBackend
from lensdff.perception.config import DEFAULT_THRESHOLDS
from lensdff.perception.embedded import (
    DEFAULT_WEIGHTS_PATH,
    CropEncoder,
    EmbeddedBackend,
    EncoderArchitecture,
    WeightsError,
    load_embedded_backend,
    read_weights,
    save_weights,
)
from lensdff.perception.evaluation import (
    SegmentSelection,
    Trial,
    evaluate_perception,
    held_out_prompts,
)
from lensdff.perception.segment import segment
from lensdff.perception.select import (
    CategoryCheck,
    known_part_names,
    library_category_check,
    library_part_names,
)
from lensdff.perception.training.captions import build_caption_bank
from lensdff.perception.vocabulary import (
    CAPTIONS_V1_CATEGORIES,
    CAPTIONS_V1_VOCABULARY,
    TrainedCategory,
    Vocabulary,
    known_vocabulary,
    trained_vocabulary,
)
from lensdff.shared.errors import NotFoundError
from lensdff.shared.messages import Scene
from lensdff.shared.sim import build_world, direct_client, make_scene, render_observation
from lensdff.shared.sim.camera import test_views
from lensdff.shared.sim.objects.library import ObjectLibrary

# The library's train split: the categories the shipped (captions-v1) weights saw, which
# tests/sim pins name by name.
BUILTIN_23 = tuple(ObjectLibrary.builtin().names(split="train"))


@pytest.fixture(scope="module")
def backend() -> EmbeddedBackend:
    return load_embedded_backend()


def trained_library() -> ObjectLibrary:
    """The library as the shipped model's training knew it: the 23 built-ins."""
    builtin = ObjectLibrary.builtin()
    return ObjectLibrary(builtin.category(name) for name in BUILTIN_23)


@pytest.fixture(scope="module")
def extra_library() -> ObjectLibrary:
    """The 23 built-ins and one category the shipped model never saw (a pitcher's shape)."""
    library = trained_library()
    library.add(
        replace(
            library.category("pitcher"),
            name="gravy boat",
            aliases=("sauce boat",),
            description="a gravy boat",
        )
    )
    return library


# ---- the vocabulary travels with the weights -------------------------------------------------
def test_the_shipped_file_has_the_captions_v1_vocabulary(backend: EmbeddedBackend) -> None:
    payload = torch.load(DEFAULT_WEIGHTS_PATH, map_location="cpu", weights_only=True)
    assert "vocabulary" not in payload and payload["caption_version"] == "captions-v1"
    _, metadata = read_weights(DEFAULT_WEIGHTS_PATH)
    assert Vocabulary.from_dict(metadata["vocabulary"]) == CAPTIONS_V1_VOCABULARY
    assert backend.vocabulary == CAPTIONS_V1_VOCABULARY
    assert trained_vocabulary(backend) == CAPTIONS_V1_VOCABULARY
    assert CAPTIONS_V1_VOCABULARY.names() == BUILTIN_23
    # The 46 named parts of the model card's 138 part captions (3 templates each).
    assert sum(len(c.parts) for c in CAPTIONS_V1_CATEGORIES) == 46
    # What the captions code names for those categories (aliases: the training's).
    captioned = {c.name: c for c in build_caption_bank().vocabulary().categories}
    for category in CAPTIONS_V1_CATEGORIES:
        assert captioned[category.name] == category
    assert CAPTIONS_V1_VOCABULARY.part_names() == library_part_names(trained_library())


def test_a_weights_file_with_a_vocabulary_entry_is_read_back(tmp_path) -> None:  # type: ignore[no-untyped-def]
    vocabulary = Vocabulary(
        (
            TrainedCategory("mug", ("teacup",), ("body", "handle")),
            TrainedCategory("kettle", ("tea kettle",), ("body", "spout", "lid")),
        )
    )
    path = tmp_path / "w.pt"
    encoder = CropEncoder(EncoderArchitecture())
    save_weights(path, encoder, caption_version="captions-v2", vocabulary=vocabulary, training={})
    assert torch.load(path, weights_only=True)["vocabulary"] == vocabulary.to_dict()
    read_encoder, metadata = read_weights(path)
    loaded = EmbeddedBackend(read_encoder, text_model=None, metadata=metadata)
    assert loaded.vocabulary == vocabulary
    assert known_part_names(loaded, trained_library()) == {"body", "handle", "spout", "lid"}


def test_a_file_without_a_vocabulary_is_captions_v1_or_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "w.pt"
    save_weights(
        path,
        CropEncoder(EncoderArchitecture()),
        caption_version="captions-v1",
        vocabulary=CAPTIONS_V1_VOCABULARY,
        training={},
    )
    payload = torch.load(path, weights_only=True)
    del payload["vocabulary"]
    torch.save(payload, path)
    assert Vocabulary.from_dict(read_weights(path)[1]["vocabulary"]) == CAPTIONS_V1_VOCABULARY
    torch.save({**payload, "caption_version": "captions-v2"}, path)
    with pytest.raises(WeightsError, match="no vocabulary entry"):
        read_weights(path)
    torch.save({**payload, "vocabulary": {"categories": [{"aliases": []}]}}, path)
    with pytest.raises(WeightsError, match="bad vocabulary entry"):
        read_weights(path)


def test_an_open_vocabulary_backend_knows_the_whole_library(extra_library) -> None:  # type: ignore[no-untyped-def]
    assert ClipBackend.vocabulary is None
    assert trained_vocabulary(object()) is None
    assert known_vocabulary(object(), extra_library).names() == tuple(extra_library.names())


# ---- the check applies to trained categories only (a colour backend) ------------------------
COLOURS_RGB = np.array(
    [(220, 30, 30), (30, 200, 30), (30, 30, 220), (240, 240, 240), (200, 170, 130), (200, 60, 200)],
    dtype=np.float32,
)
COLOURS = ("red", "green", "blue", "white", "wood", "pink")


def colour_features(rgb: np.ndarray) -> np.ndarray:
    distance2 = ((rgb[..., None, :].astype(np.float32) - COLOURS_RGB) ** 2).sum(axis=-1)
    return normalize(np.exp(-(distance2 - distance2.min(axis=-1, keepdims=True)) / 3200.0))


@dataclass
class ColourBackend:
    """Pixel features are colours, a prompt's feature the colour words it holds."""

    name: str = "test-colour"
    feature_dim: int = len(COLOURS)
    device: str = "cpu"

    def encode_text(self, prompts: list[str]) -> np.ndarray:
        out = np.array([[c in p for c in COLOURS] for p in prompts], dtype=np.float32)
        return normalize(out)

    def encode_image(self, rgb: np.ndarray) -> DenseFeatures:
        return self.encode_crop(rgb, (0, 0, rgb.shape[1], rgb.shape[0]))

    def encode_crop(self, rgb: np.ndarray, box_xyxy: tuple[int, int, int, int]) -> DenseFeatures:
        x0, y0, x1, y1 = box_xyxy
        return DenseFeatures(colour_features(rgb[y0:y1:2, x0:x1:2]), x0, y0, 2.0, 2.0)


def _colour_check(backend: ColourBackend, untrained: tuple[str, ...]) -> CategoryCheck:
    trained = tuple(c for c in COLOURS if c not in untrained)
    return CategoryCheck(
        names=trained,
        captions=backend.encode_text(list(trained)),
        text_temperature=0.1,
        vision_temperature=0.04,
        min_agreement=0.03,
        naming_captions=backend.encode_text(list(trained + untrained)) if untrained else None,
        naming_trained=(True,) * len(trained) + (False,) * len(untrained) if untrained else (),
    )


def _outcome(*args, **kwargs) -> tuple:  # type: ignore[no-untyped-def]
    """What `segment` selected (winner, score, mask) or the not-found's details."""
    try:
        found = segment(*args, **kwargs)
    except NotFoundError as error:
        return ("not_found", error.details.get("looks_like"), error.details.get("best_score"))
    return (found.index, found.score, found.mask.tobytes())


def test_a_prompt_for_an_untrained_category_is_selected_by_its_score() -> None:
    scene = make_scene(1000)  # frying pan, gum package, mustard bottle: blue, green, red
    with direct_client() as client:
        build_world(scene, client)
        view = render_observation(client, test_views(scene)[0])
    arrays = (view.rgb, view.depth_m, view.K, view.T_world_camera)
    backend = ColourBackend()
    closed = _colour_check(backend, untrained=())
    with_pink = _colour_check(backend, untrained=("pink",))
    pink = backend.encode_text(["the pink object"])[0]  # no object is pink
    assert closed.applies_to(pink) and not with_pink.applies_to(pink)
    # Checked (pink trained): refused as looking like another colour. Untrained: the score
    # alone picks, as without a check.
    with pytest.raises(NotFoundError, match="looks like a"):
        segment(*arrays, pink, backend, threshold=0.0, category_check=closed)
    unchecked = _outcome(*arrays, pink, backend, threshold=0.0)
    assert unchecked[0] != "not_found"
    assert _outcome(*arrays, pink, backend, threshold=0.0, category_check=with_pink) == unchecked
    # Trained prompts, present or absent, are checked as before: absent ones not found.
    white = backend.encode_text(["the white object"])[0]
    assert with_pink.applies_to(white)
    with pytest.raises(NotFoundError, match="looks like a"):
        segment(*arrays, white, backend, threshold=0.0, category_check=with_pink)
    for colour in ("red", "green", "blue"):
        prompt = backend.encode_text([f"the {colour} object"])[0]
        assert _outcome(
            *arrays, prompt, backend, threshold=0.5, category_check=with_pink
        ) == _outcome(*arrays, prompt, backend, threshold=0.5, category_check=closed)


# ---- the shipped model with an extra untrained library category -----------------------------
def _trial_key(trial: Trial) -> tuple:
    return (trial.seed, trial.target, trial.kind, trial.prompt, trial.hit, trial.not_found,
            trial.looks_like, trial.n_points)  # fmt: skip


def test_an_extra_untrained_category_leaves_the_selection_of_trained_objects_as_it_was(
    backend: EmbeddedBackend, extra_library: ObjectLibrary
) -> None:
    plain = library_category_check(backend, trained_library())
    extended = library_category_check(backend, extra_library)
    assert plain.naming_captions is None  # every library category is trained
    assert extended.names == plain.names == BUILTIN_23
    np.testing.assert_array_equal(extended.captions, plain.captions)
    assert known_part_names(backend, extra_library) == known_part_names(backend, trained_library())
    # The built-in library, validation and held-out categories included: the same check.
    builtin = library_category_check(backend)
    assert builtin.names == BUILTIN_23 and builtin.naming_captions is not None
    np.testing.assert_array_equal(builtin.captions, plain.captions)

    def prompts(seed: int, scene: Scene, target: str, category: str, colour: str):  # type: ignore[no-untyped-def]
        in_scene = {item.category for item in scene.objects}
        absent = [f"the {name}" for name in BUILTIN_23 if name not in in_scene][::4]
        return {
            "named": [f"the {category}", f"a {colour} {category}"],
            "paraphrase": held_out_prompts(category, colour),
            "absent": absent,
        }

    def trials(check: CategoryCheck) -> list[tuple]:  # type: ignore[type-arg]
        selection = SegmentSelection(threshold=DEFAULT_THRESHOLDS["embedded"], category_check=check)
        evaluation = evaluate_perception(
            backend, (1, 2), selection=selection, prompts=prompts, show_progress=False
        )
        return [_trial_key(t) for t in evaluation.trials]

    before = trials(plain)
    assert trials(extended) == before
    assert any(key[2] == "absent" and key[5] for key in before)  # absent objects: not_found


def test_a_prompt_for_the_untrained_category_goes_by_its_score(
    backend: EmbeddedBackend, extra_library: ObjectLibrary
) -> None:
    extended = library_category_check(backend, extra_library)
    boat, teacup, jug = backend.encode_text(["the gravy boat", "a teacup", "a jug for water"])
    assert not extended.applies_to(boat)
    assert extended.applies_to(teacup) and extended.applies_to(jug)
    scene = make_scene(3, ["mug", "soup can", "hammer"])
    with direct_client() as client:
        build_world(scene, client)
        view = render_observation(client, test_views(scene, "mug")[0])
    arrays = (view.rgb, view.depth_m, view.K, view.T_world_camera)
    threshold = DEFAULT_THRESHOLDS["embedded"]
    assert _outcome(
        *arrays, boat, backend, threshold=threshold, category_check=extended
    ) == _outcome(*arrays, boat, backend, threshold=threshold)
