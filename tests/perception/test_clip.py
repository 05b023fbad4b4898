"""CLIP backend on a randomly initialised CLIPModel of the real architecture, saved to disk.

The model and tokenizer are written to a temporary directory exactly as
`save_pretrained` writes downloaded weights, and read back through `load_clip_backend`,
the path a user's weights take. Nothing is downloaded.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from lensdff.perception.backend import VisionLanguageBackend
from lensdff.perception.clip import (
    ClipBackend,
    WeightsError,
    load_clip_backend,
    network_input_size,
    preprocess,
)
from lensdff.shared.errors import BadRequestError, UnavailableError
from safetensors.torch import save_file
from tokenizers import pre_tokenizers
from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

PATCH = 16
IMAGE = 64  # pretrained input 64x64 -> 4x4 patch grid
PROJECTION_DIM = 24


def tiny_tokenizer() -> CLIPTokenizer:
    """CLIP's byte-level BPE with no merges: every byte (word-final or not) is one token."""
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    for suffix in ("", "</w>"):
        for char in alphabet:
            vocab[char + suffix] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[])


def save_tiny_clip(directory: Path, vision_layers: int, seed: int = 0) -> Path:
    """A random CLIPModel (hidden 32, 2 heads, image 64, patch 16) + tokenizer in `directory`."""
    tokenizer = tiny_tokenizer()
    config = CLIPConfig(
        text_config={
            "vocab_size": len(tokenizer),
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "max_position_embeddings": 32,
            "bos_token_id": tokenizer.bos_token_id,
            "eos_token_id": tokenizer.eos_token_id,
            "pad_token_id": tokenizer.pad_token_id,
        },
        vision_config={
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": vision_layers,
            "num_attention_heads": 2,
            "image_size": IMAGE,
            "patch_size": PATCH,
        },
        projection_dim=PROJECTION_DIM,
    )
    torch.manual_seed(seed)
    CLIPModel(config).save_pretrained(directory)
    tokenizer.save_pretrained(directory)
    return directory


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_clip(tmp_path_factory.mktemp("tiny-clip"), vision_layers=2)


@pytest.fixture(scope="module")
def backend(clip_dir: Path) -> ClipBackend:
    return load_clip_backend(clip_dir)


@pytest.fixture(scope="module")
def one_layer_backend(tmp_path_factory: pytest.TempPathFactory) -> ClipBackend:
    """One vision layer: with q-k attention skipped in it, patch tokens never mix."""
    return load_clip_backend(save_tiny_clip(tmp_path_factory.mktemp("one-layer"), 1))


def random_rgb(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def changed_cells(a: np.ndarray, b: np.ndarray, tol: float = 1e-5) -> list[tuple[int, int]]:
    """Grid cells (row, col) whose features differ between grids a and b (h, w, D)."""
    rows, cols = np.nonzero(np.linalg.norm(a - b, axis=-1) > tol)
    return sorted(zip(rows.tolist(), cols.tolist(), strict=True))


# --- loading and the contract ---------------------------------------------------------------


def test_backend_meets_the_contract(backend: ClipBackend, clip_dir: Path) -> None:
    assert isinstance(backend, VisionLanguageBackend)
    assert backend.name == f"clip:{clip_dir.name}"
    assert backend.feature_dim == PROJECTION_DIM
    assert backend.device == "cpu"
    assert next(backend.model.parameters()).device.type == "cpu"
    assert next(backend.model.parameters()).dtype == torch.float32


def test_loaded_weights_are_the_saved_ones(backend: ClipBackend, clip_dir: Path) -> None:
    saved = CLIPModel.from_pretrained(clip_dir, local_files_only=True).state_dict()
    loaded = backend.model.state_dict()
    assert saved.keys() == loaded.keys()
    for key, tensor in saved.items():
        assert torch.equal(tensor, loaded[key]), key


# --- text ----------------------------------------------------------------------------------


def test_text_features_are_unit_float32_and_distinct(backend: ClipBackend) -> None:
    features = backend.encode_text(["a red mug", "a blue bottle", "the handle of a mug"])
    assert features.shape == (3, PROJECTION_DIM)
    assert features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(features, axis=1), 1.0, atol=1e-5)
    assert np.abs(features[0] @ features[1]) < 0.999


def test_text_features_equal_clipmodel_forward(backend: ClipBackend) -> None:
    prompts = ["a red mug", "cat"]
    tokens = backend.tokenizer(prompts, padding=True, return_tensors="pt")
    pixels = torch.zeros(1, 3, IMAGE, IMAGE)
    with torch.inference_mode():
        reference = backend.model(**tokens, pixel_values=pixels).text_embeds.numpy()
    np.testing.assert_allclose(backend.encode_text(prompts), reference, atol=1e-5)


def test_text_features_do_not_depend_on_batch_padding(backend: ClipBackend) -> None:
    alone = backend.encode_text(["cat"])
    padded = backend.encode_text(["cat", "a much longer prompt about a mug"])
    np.testing.assert_allclose(alone[0], padded[0], atol=1e-5)


def test_long_prompts_are_truncated_to_the_context(backend: ClipBackend) -> None:
    features = backend.encode_text(["mug " * 100])  # 400 tokens > 32 positions
    assert features.shape == (1, PROJECTION_DIM)
    assert np.isfinite(features).all()


def test_bad_prompts_are_refused(backend: ClipBackend) -> None:
    with pytest.raises(BadRequestError, match="list of strings"):
        backend.encode_text("a mug")  # type: ignore[arg-type]
    with pytest.raises(BadRequestError, match="prompt 1"):
        backend.encode_text(["a mug", "  "])
    assert backend.encode_text([]).shape == (0, PROJECTION_DIM)


# --- dense image features ------------------------------------------------------------------


def test_image_grid_shape_dtype_norm_and_stride(backend: ClipBackend) -> None:
    features = backend.encode_image(random_rgb(48, 96))  # -> network input 64 x 128
    assert features.grid.shape == (4, 8, PROJECTION_DIM)
    assert features.grid.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(features.grid, axis=-1), 1.0, atol=1e-5)
    assert (features.x0, features.y0) == (0.0, 0.0)
    assert (features.scale_x, features.scale_y) == (12.0, 12.0)
    sampled = features.sample(np.array([[0, 0], [95, 47], [50.5, 20.25]]))
    assert sampled.shape == (3, PROJECTION_DIM)
    assert features.upsample(48, 96).shape == (48, 96, PROJECTION_DIM)


def test_image_size_sets_the_grid(clip_dir: Path) -> None:
    big = load_clip_backend(clip_dir, image_size=128)
    features = big.encode_image(random_rgb(64, 64))
    assert features.grid.shape == (8, 8, PROJECTION_DIM)
    assert features.scale_x == 8.0


def test_network_input_keeps_aspect_patch_multiples_and_caps_thin_images() -> None:
    assert network_input_size(480, 640, 224, 16, 3.0) == (224, 304)  # 298.7 -> 19 patches
    assert network_input_size(640, 480, 224, 16, 3.0) == (304, 224)
    assert network_input_size(10, 1000, 64, 16, 3.0) == (64, 192)
    assert network_input_size(3, 3, 64, 16, 3.0) == (64, 64)


def test_preprocess_normalises_with_clip_mean_and_std() -> None:
    mean = torch.tensor([0.5, 0.25, 0.0])
    std = torch.tensor([0.5, 0.25, 1.0])
    rgb = np.full((2, 3, 3), 255, dtype=np.uint8)
    pixels = preprocess(rgb, (2, 3), mean, std)
    assert pixels.shape == (1, 3, 2, 3)
    np.testing.assert_allclose(pixels[0, :, 0, 0].numpy(), [1.0, 3.0, 1.0], atol=1e-6)


def test_dense_features_are_maskclip_self_attention_of_the_last_layer(
    backend: ClipBackend,
) -> None:
    """Reference: the stock last layer with attention masked to each token itself."""
    rgb = random_rgb(64, 128, seed=3)
    ours = backend.encode_image(rgb).grid
    model = backend.model
    vision = model.vision_model
    pixels = preprocess(rgb, (64, 128), backend._mean, backend._std)
    with torch.inference_mode():
        hidden = vision.pre_layrnorm(vision.embeddings(pixels, interpolate_pos_encoding=True))
        for layer in vision.encoder.layers[:-1]:
            hidden = layer(hidden, None)
        tokens = hidden.shape[1]
        self_only = torch.full((1, 1, tokens, tokens), -1e9)
        self_only.diagonal(dim1=-2, dim2=-1).zero_()
        hidden = vision.encoder.layers[-1](hidden, self_only)
        reference = F.normalize(
            model.visual_projection(vision.post_layernorm(hidden[:, 1:])), dim=-1
        )
    np.testing.assert_allclose(ours, reference.reshape(4, 8, -1).numpy(), atol=1e-5)


def test_earlier_layers_still_mix_patches(backend: ClipBackend) -> None:
    """Only the last layer skips attention: in a 2-layer model one patch reaches all cells."""
    rgb = random_rgb(64, 128, seed=4)
    edited = rgb.copy()
    edited[16:32, 80:96] = 255 - edited[16:32, 80:96]
    cells = changed_cells(backend.encode_image(rgb).grid, backend.encode_image(edited).grid)
    assert len(cells) == 4 * 8


def test_a_patch_change_moves_only_its_own_cell(one_layer_backend: ClipBackend) -> None:
    rgb = random_rgb(64, 128, seed=1)  # network input as is: 4 x 8 patches of 16 px
    edited = rgb.copy()
    edited[16:32, 80:96] = 255 - edited[16:32, 80:96]  # patch row 1, column 5
    before = one_layer_backend.encode_image(rgb)
    after = one_layer_backend.encode_image(edited)
    assert changed_cells(before.grid, after.grid) == [(1, 5)]
    # sample() at the edited pixels reads that cell
    moved = np.linalg.norm(before.sample([[88, 24]]) - after.sample([[88, 24]]))
    still = np.linalg.norm(before.sample([[8, 56]]) - after.sample([[8, 56]]))
    assert moved > 1e-3 and still < 1e-6


def test_cells_align_to_pixels_through_the_resize(one_layer_backend: ClipBackend) -> None:
    rgb = random_rgb(32, 64, seed=2)  # upscaled x2 to 64 x 128: a cell covers 8 x 8 px
    edited = rgb.copy()
    edited[10:14, 42:46] = 255 - edited[10:14, 42:46]  # inside cell row 1, column 5
    before = one_layer_backend.encode_image(rgb)
    after = one_layer_backend.encode_image(edited)
    assert (before.scale_x, before.scale_y) == (8.0, 8.0)
    assert changed_cells(before.grid, after.grid) == [(1, 5)]


def test_crop_is_encoded_alone_and_placed_in_image_pixels(
    one_layer_backend: ClipBackend,
) -> None:
    rgb = random_rgb(100, 150, seed=5)
    box = (40, 20, 104, 52)  # 64 x 32 crop -> network input 128 x 64 (image_size 64)
    crop = one_layer_backend.encode_crop(rgb, box)
    alone = one_layer_backend.encode_image(np.ascontiguousarray(rgb[20:52, 40:104]))
    np.testing.assert_array_equal(crop.grid, alone.grid)
    assert crop.grid.shape[:2] == (4, 8)
    assert (crop.x0, crop.y0, crop.scale_x, crop.scale_y) == (40.0, 20.0, 8.0, 8.0)
    # a change at full-image pixels u 74..77, v 30..33 lands in the cell covering them
    edited = rgb.copy()
    edited[30:34, 74:78] = 255 - edited[30:34, 74:78]
    after = one_layer_backend.encode_crop(edited, box)
    column, row = int((76 - crop.x0) // crop.scale_x), int((32 - crop.y0) // crop.scale_y)
    assert (row, column) == (1, 4)
    assert changed_cells(crop.grid, after.grid) == [(row, column)]
    # a change outside the box changes nothing
    outside = rgb.copy()
    outside[60:, :] = 0
    np.testing.assert_array_equal(one_layer_backend.encode_crop(outside, box).grid, crop.grid)


def test_bad_images_and_boxes_are_refused(backend: ClipBackend) -> None:
    rgb = random_rgb(32, 32)
    with pytest.raises(BadRequestError, match="uint8"):
        backend.encode_image(rgb.astype(np.float32))
    with pytest.raises(BadRequestError, match=r"\(H, W, 3\)"):
        backend.encode_image(rgb[:, :, 0])
    with pytest.raises(BadRequestError, match="inside"):
        backend.encode_crop(rgb, (10, 10, 40, 20))
    with pytest.raises(BadRequestError, match="inside"):
        backend.encode_crop(rgb, (10, 10, 10, 20))
    with pytest.raises(BadRequestError, match="4 integers"):
        backend.encode_crop(rgb, (1, 2, 3))  # type: ignore[arg-type]


# --- single state-dict files ---------------------------------------------------------------


def state_dict_beside_config(clip_dir: Path, target: Path, suffix: str) -> Path:
    """A directory with config + tokenizer but weights as one state-dict file."""
    target.mkdir()
    for item in clip_dir.iterdir():
        if item.name != "model.safetensors":
            shutil.copy(item, target / item.name)
    state = CLIPModel.from_pretrained(clip_dir, local_files_only=True).state_dict()
    path = target / f"weights{suffix}"
    if suffix == ".safetensors":
        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    else:
        torch.save(state, path)
    return path


@pytest.mark.parametrize("suffix", [".safetensors", ".bin"])
def test_single_state_dict_file_loads_the_same_model(
    backend: ClipBackend, clip_dir: Path, tmp_path: Path, suffix: str
) -> None:
    path = state_dict_beside_config(clip_dir, tmp_path / "single", suffix)
    single = load_clip_backend(path)
    assert single.name == f"clip:single/weights{suffix}"
    rgb = random_rgb(40, 60, seed=6)
    np.testing.assert_allclose(
        single.encode_image(rgb).grid, backend.encode_image(rgb).grid, atol=1e-6
    )
    np.testing.assert_allclose(single.encode_text(["mug"]), backend.encode_text(["mug"]), atol=1e-6)


def test_vocab_and_merges_tokenizer_layout_loads(
    backend: ClipBackend, clip_dir: Path, tmp_path: Path
) -> None:
    """Older CLIP repositories ship vocab.json + merges.txt instead of tokenizer.json."""
    legacy = tmp_path / "legacy"
    shutil.copytree(clip_dir, legacy)
    (legacy / "tokenizer.json").unlink()
    (legacy / "vocab.json").write_text(json.dumps(backend.tokenizer.get_vocab()))
    (legacy / "merges.txt").write_text("#version: 0.2\n")
    prompts = ["a red mug", "cat"]
    np.testing.assert_allclose(
        load_clip_backend(legacy).encode_text(prompts), backend.encode_text(prompts), atol=1e-6
    )


def test_preprocessor_config_sets_the_normalisation(clip_dir: Path, tmp_path: Path) -> None:
    custom = tmp_path / "custom"
    shutil.copytree(clip_dir, custom)
    (custom / "preprocessor_config.json").write_text(
        json.dumps({"image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5]})
    )
    rgb = random_rgb(64, 64, seed=7)
    a = load_clip_backend(clip_dir).encode_image(rgb).grid
    b = load_clip_backend(custom).encode_image(rgb).grid
    assert np.abs(a - b).max() > 1e-3


# --- errors --------------------------------------------------------------------------------


def test_missing_path_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(WeightsError, match="nowhere.*do not exist.*config.json") as info:
        load_clip_backend(missing)
    assert isinstance(info.value, UnavailableError)


def test_directory_without_config(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r"has no config\.json"):
        load_clip_backend(tmp_path)


def test_config_that_is_not_clip(clip_dir: Path, tmp_path: Path) -> None:
    other = tmp_path / "bert"
    shutil.copytree(clip_dir, other)
    (other / "config.json").write_text(json.dumps({"model_type": "bert", "hidden_size": 32}))
    with pytest.raises(WeightsError, match="model_type 'bert', expected 'clip'"):
        load_clip_backend(other)
    (other / "config.json").write_text("{not json")
    with pytest.raises(WeightsError, match="not readable JSON"):
        load_clip_backend(other)


def test_truncated_safetensors(clip_dir: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(clip_dir, broken)
    weights = broken / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(WeightsError, match="broken.*truncated"):
        load_clip_backend(broken)


def test_truncated_single_file(clip_dir: Path, tmp_path: Path) -> None:
    for suffix in (".safetensors", ".bin"):
        path = state_dict_beside_config(clip_dir, tmp_path / f"cut{suffix[1:]}", suffix)
        path.write_bytes(path.read_bytes()[:1000])
        with pytest.raises(WeightsError, match=f"weights{suffix}.*state dict"):
            load_clip_backend(path)


def test_state_dict_of_another_model(clip_dir: Path, tmp_path: Path) -> None:
    path = state_dict_beside_config(clip_dir, tmp_path / "foreign", ".safetensors")
    save_file({"visual.conv1.weight": torch.zeros(2, 2)}, str(path))
    with pytest.raises(WeightsError, match="missing tensors.*convert_clip_original"):
        load_clip_backend(path)


def test_directory_without_weights_or_tokenizer(clip_dir: Path, tmp_path: Path) -> None:
    no_weights = tmp_path / "no-weights"
    shutil.copytree(clip_dir, no_weights)
    (no_weights / "model.safetensors").unlink()
    with pytest.raises(WeightsError, match="no weights file.*model.safetensors"):
        load_clip_backend(no_weights)
    no_tokenizer = tmp_path / "no-tokenizer"
    shutil.copytree(clip_dir, no_tokenizer)
    (no_tokenizer / "tokenizer.json").unlink()
    with pytest.raises(WeightsError, match="no CLIP tokenizer"):
        load_clip_backend(no_tokenizer)


def test_unknown_weights_suffix(clip_dir: Path) -> None:
    with pytest.raises(WeightsError, match="suffix '.json'"):
        load_clip_backend(clip_dir / "config.json")


def test_device_handling(clip_dir: Path) -> None:
    with pytest.raises(BadRequestError, match="'tpu'"):
        load_clip_backend(clip_dir, device="tpu")
    with pytest.raises(BadRequestError, match="image_size"):
        load_clip_backend(clip_dir, image_size=0)
    if torch.cuda.is_available():
        on_gpu = load_clip_backend(clip_dir, device="cuda")
        assert on_gpu.device.startswith("cuda")
        assert on_gpu.encode_image(random_rgb(32, 32)).grid.dtype == np.float32
    else:
        with pytest.raises(UnavailableError, match="CUDA is not available"):
            load_clip_backend(clip_dir, device="cuda")
