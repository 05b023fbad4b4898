"""CLIP vision-language backend: a real `transformers` CLIPModel with MaskCLIP dense features.

Text goes through CLIP's text tower (EOS-pooled, text projection). Pixels go through the
vision tower with the last transformer layer changed as in MaskCLIP (Zhou et al. 2022,
"Extract Free Dense Labels from CLIP"): each patch token skips the query-key attention and
keeps only its own value embedding, which passes the output projection, the layer's
residual and MLP, the post-layernorm and the visual projection. That gives one feature
per patch in the joint text-image space.

Weights are read from local files only (nothing is downloaded):
- a Hugging Face CLIP directory as `CLIPModel.from_pretrained(dir)` reads it: `config.json`
  (model_type "clip"), `model.safetensors` or `pytorch_model.bin` (or a sharded index), and
  tokenizer files (`tokenizer.json`, or `vocab.json` + `merges.txt`); optionally
  `preprocessor_config.json` for the normalisation mean and std;
- or a single `.safetensors` / `.bin` / `.pt` / `.pth` file holding the state dict of a
  `transformers` CLIPModel (keys such as `vision_model.embeddings.patch_embedding.weight`)
  in a directory that also holds the `config.json` and tokenizer files above. OpenAI's
  original `.pt` checkpoints use other key names: convert them first with the script
  `convert_clip_original_pytorch_to_hf.py` from the transformers source repository.

Preprocessing is done here with torch (no torchvision, no CLIPImageProcessor): the image is
resized, keeping its aspect ratio, so that its short side is `image_size` and both sides are
multiples of the patch size; position embeddings are interpolated for any grid other than
the pretrained one. No centre crop: the feature grid covers the whole image or crop.
"""

from __future__ import annotations

import json
import logging
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from lensdff.perception.backend import DenseFeatures
from lensdff.shared.errors import BadRequestError, UnavailableError
from safetensors import SafetensorError
from safetensors.torch import load_file as load_safetensors
from transformers import AutoTokenizer, CLIPConfig, CLIPModel

logger = logging.getLogger(__name__)

# CLIP's published normalisation (RGB, on pixel values scaled to [0, 1]); used when the
# weights directory has no preprocessor_config.json.
CLIP_IMAGE_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_IMAGE_STD = (0.26862954, 0.26130258, 0.27577711)

CONFIG_FILE = "config.json"
PREPROCESSOR_FILE = "preprocessor_config.json"
# What `CLIPModel.from_pretrained` accepts in a directory, in its order of preference.
WEIGHTS_FILES = (
    "model.safetensors",
    "model.safetensors.index.json",
    "pytorch_model.bin",
    "pytorch_model.bin.index.json",
)
STATE_DICT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth")
TOKENIZER_FILE_SETS = (("tokenizer.json",), ("vocab.json", "merges.txt"))
EXPECTED_LAYOUT = (
    "a Hugging Face CLIP directory (config.json with model_type 'clip', model.safetensors or "
    "pytorch_model.bin, tokenizer.json or vocab.json + merges.txt), or a .safetensors/.bin "
    "state dict of a transformers CLIPModel in a directory holding that config.json and "
    "tokenizer"
)
# Errors that reading a damaged or foreign weights file raises (safetensors, pickle, torch).
_READ_ERRORS = (
    OSError,
    ValueError,
    RuntimeError,
    EOFError,
    KeyError,
    pickle.UnpicklingError,
    SafetensorError,
)


class WeightsError(UnavailableError):
    """Model weights are missing, damaged, or not what the backend expects."""


@dataclass(frozen=True)
class ClipBackendConfig:
    """Tunables of the CLIP backend.

    image_size: short side of the network input in pixels; None takes the model's own
        (vision_config.image_size, 224 for ViT-B/16). Larger gives a finer feature grid.
    max_aspect_ratio: the long side of the network input is at most this times the short
        side; a longer image is squeezed to it (bounds the token count of thin crops).
    """

    image_size: int | None = None
    max_aspect_ratio: float = 3.0


def resolve_device(device: str) -> torch.device:
    """ "cpu", "cuda" or "cuda:i" -> a torch device that exists on this machine.

    Raises BadRequestError for another string, UnavailableError when CUDA (or GPU i) is
    not available here.
    """
    try:
        torch_device = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise BadRequestError(f"device {device!r} is not a torch device name: {exc}") from exc
    if torch_device.type == "cpu":
        return torch_device
    if torch_device.type != "cuda":
        raise BadRequestError(f"device {device!r}: the CLIP backend runs on 'cpu' or 'cuda[:i]'")
    if not torch.cuda.is_available():
        raise UnavailableError(
            f"device {device!r} asked for, but CUDA is not available on this machine "
            f"(torch {torch.__version__}, built with CUDA {torch.version.cuda}); use device='cpu'"
        )
    index = torch_device.index if torch_device.index is not None else torch.cuda.current_device()
    if index >= torch.cuda.device_count():
        raise UnavailableError(
            f"device {device!r} asked for, but this machine has {torch.cuda.device_count()} "
            "CUDA device(s)"
        )
    return torch.device("cuda", index)


def network_input_size(
    height: int, width: int, short_side: int, patch_size: int, max_aspect_ratio: float
) -> tuple[int, int]:
    """Network input (rows, cols) for an image of (height, width) pixels.

    The short side becomes `short_side`, the long side follows the aspect ratio (capped at
    `max_aspect_ratio` times the short side), both rounded to a multiple of `patch_size`
    (at least one patch).
    """
    scale = short_side / min(height, width)
    long_cap = short_side * max_aspect_ratio

    def side(pixels: int) -> int:
        scaled = min(pixels * scale, long_cap)
        return max(patch_size, int(round(scaled / patch_size)) * patch_size)

    return side(height), side(width)


def preprocess(
    rgb: np.ndarray,
    size_hw: tuple[int, int],
    mean: torch.Tensor,
    std: torch.Tensor,
) -> torch.Tensor:
    """(H, W, 3) uint8 -> (1, 3, h, w) float32 on `mean`'s device, CLIP-normalised.

    Resizing is bicubic with antialiasing over the whole image (pixel-area aligned, so input
    pixel rows [k * H/h, (k+1) * H/h) land on network row k); `mean`, `std` are (3,) float32.
    """
    image = torch.from_numpy(np.ascontiguousarray(rgb)).to(mean.device)
    image = image.permute(2, 0, 1)[None].to(torch.float32) / 255.0  # (1, 3, H, W) in [0, 1]
    if tuple(image.shape[2:]) != tuple(size_hw):
        image = F.interpolate(
            image, size=size_hw, mode="bicubic", align_corners=False, antialias=True
        ).clamp_(0.0, 1.0)  # bicubic overshoots; PIL clamps the same way
    return (image - mean[None, :, None, None]) / std[None, :, None, None]


def maskclip_patch_features(model: CLIPModel, pixel_values: torch.Tensor) -> torch.Tensor:
    """MaskCLIP dense features: (B, 3, h, w) normalised pixels -> (B, h/p, w/p, D) unit norm.

    Layers 0..L-2 run unchanged. In the last layer each token keeps its own value
    embedding instead of the attention-weighted mix (q-k attention skipped), then the
    layer's output projection, residual and MLP, as MaskCLIP's ViT does; then
    post_layernorm and visual_projection map each patch token into the joint space.
    The CLS token is dropped; grid rows go top to bottom, columns left to right.
    """
    vision = model.vision_model
    patch_size = vision.config.patch_size
    rows, cols = pixel_values.shape[2] // patch_size, pixel_values.shape[3] // patch_size
    hidden = vision.embeddings(pixel_values, interpolate_pos_encoding=True)  # (B, 1 + n, C)
    hidden = vision.pre_layrnorm(hidden)
    layers = vision.encoder.layers
    for layer in layers[:-1]:
        hidden = layer(hidden, None)
    last = layers[-1]
    attn = last.self_attn
    values = attn.out_proj(attn.v_proj(last.layer_norm1(hidden)))  # identity attention
    tokens = hidden + values
    tokens = tokens + last.mlp(last.layer_norm2(tokens))
    patches = vision.post_layernorm(tokens[:, 1:])  # (B, n, C), row-major over the grid
    features = F.normalize(model.visual_projection(patches), dim=-1)
    return features.reshape(pixel_values.shape[0], rows, cols, -1)


class ClipBackend:
    """A VisionLanguageBackend on a loaded CLIPModel; build it with `load_clip_backend`."""

    # Open vocabulary: no trained category list, so no category check by default, and a
    # check turned on takes every library category as known.
    vocabulary = None

    def __init__(
        self,
        model: CLIPModel,
        tokenizer: Any,
        *,
        name: str,
        device: torch.device,
        config: ClipBackendConfig = ClipBackendConfig(),
        image_mean: tuple[float, float, float] = CLIP_IMAGE_MEAN,
        image_std: tuple[float, float, float] = CLIP_IMAGE_STD,
    ) -> None:
        model.to(device).eval()  # type: ignore[arg-type]  # transformers mistypes .to
        self.model = model
        self.tokenizer = tokenizer
        self.name = name
        self.device = str(device)
        clip_config: Any = model.config  # transformers types its sub-configs loosely
        self.feature_dim = int(clip_config.projection_dim)
        self.patch_size = int(clip_config.vision_config.patch_size)
        self.image_size = int(config.image_size or clip_config.vision_config.image_size)
        if self.image_size < self.patch_size:
            raise BadRequestError(
                f"image_size {self.image_size} is smaller than the patch size {self.patch_size}"
            )
        if config.max_aspect_ratio < 1.0:
            raise BadRequestError(f"max_aspect_ratio {config.max_aspect_ratio} must be >= 1")
        self.config = config
        self.max_text_tokens = int(clip_config.text_config.max_position_embeddings)
        self._mean = torch.tensor(image_mean, dtype=torch.float32, device=device)
        self._std = torch.tensor(image_std, dtype=torch.float32, device=device)

    def encode_text(self, prompts: list[str]) -> np.ndarray:
        """Prompts -> (n, D) float32, unit norm (EOS token of the text tower, projected)."""
        if isinstance(prompts, str) or not isinstance(prompts, list | tuple):
            raise BadRequestError(f"prompts must be a list of strings, got {type(prompts)}")
        for index, prompt in enumerate(prompts):
            if not isinstance(prompt, str) or not prompt.strip():
                raise BadRequestError(f"prompt {index} must be a non-empty string: {prompt!r}")
        if not prompts:
            return np.zeros((0, self.feature_dim), dtype=np.float32)
        tokens = self.tokenizer(
            list(prompts),
            padding=True,
            truncation=True,
            max_length=self.max_text_tokens,
            return_tensors="pt",
        )
        with torch.inference_mode():
            text = self.model.text_model(
                input_ids=tokens["input_ids"].to(self.model.device),
                attention_mask=tokens["attention_mask"].to(self.model.device),
            )
            embeds = F.normalize(self.model.text_projection(text.pooler_output), dim=-1)
        return embeds.to(torch.float32).cpu().numpy()

    def encode_image(self, rgb: np.ndarray) -> DenseFeatures:
        """(H, W, 3) uint8 -> DenseFeatures (h, w, D) covering the whole image.

        The grid is the network's patch grid: cell (i, j) covers image pixels
        [j * W/w, (j+1) * W/w) x [i * H/h, (i+1) * H/h).
        """
        _check_rgb(rgb)
        return self._encode(rgb, 0, 0)

    def encode_crop(self, rgb: np.ndarray, box_xyxy: tuple[int, int, int, int]) -> DenseFeatures:
        """Features of the crop [x0, x1) x [y0, y1) of (H, W, 3) uint8 `rgb`, in image pixels.

        The crop is resized and encoded on its own (as the paper feeds CLIP the object's
        box); the result's x0, y0, scale map its grid back to full-image pixels.
        """
        _check_rgb(rgb)
        height, width = rgb.shape[:2]
        try:
            x0, y0, x1, y1 = (int(v) for v in box_xyxy)
        except (TypeError, ValueError) as exc:
            raise BadRequestError(f"box_xyxy must be 4 integers, got {box_xyxy!r}") from exc
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise BadRequestError(
                f"box_xyxy {box_xyxy!r} is not a non-empty box inside the {width}x{height} image"
            )
        return self._encode(rgb[y0:y1, x0:x1], x0, y0)

    def _encode(self, rgb: np.ndarray, x0: int, y0: int) -> DenseFeatures:
        height, width = rgb.shape[:2]
        size_hw = network_input_size(
            height, width, self.image_size, self.patch_size, self.config.max_aspect_ratio
        )
        with torch.inference_mode():
            pixels = preprocess(rgb, size_hw, self._mean, self._std)
            grid = maskclip_patch_features(self.model, pixels)[0]
        grid_np = grid.to(torch.float32).cpu().numpy()
        rows, cols = grid_np.shape[:2]
        return DenseFeatures(
            grid=grid_np,
            x0=float(x0),
            y0=float(y0),
            scale_x=width / cols,
            scale_y=height / rows,
        )


def load_clip_backend(
    weights: Path,
    device: str = "cpu",
    image_size: int | None = None,
    config: ClipBackendConfig | None = None,
) -> ClipBackend:
    """Load CLIP from local `weights` (a directory or a state-dict file, see module doc).

    `image_size` (short side of the network input, pixels) overrides `config.image_size`.
    Raises WeightsError naming the path and what was expected when the files are missing,
    damaged or not CLIP; BadRequestError / UnavailableError for a bad or absent device.
    """
    config = config or ClipBackendConfig()
    if image_size is not None:
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size <= 0:
            raise BadRequestError(f"image_size must be a positive integer, got {image_size!r}")
        config = ClipBackendConfig(image_size=image_size, max_aspect_ratio=config.max_aspect_ratio)
    torch_device = resolve_device(device)  # fail before reading hundreds of MB
    weights = Path(weights).expanduser()
    if not weights.exists():
        raise WeightsError(f"CLIP weights {weights} do not exist; expected {EXPECTED_LAYOUT}")
    if weights.is_dir():
        model_dir, state_file = weights, None
        name = f"clip:{weights.resolve().name}"
    else:
        if weights.suffix not in STATE_DICT_SUFFIXES:
            raise WeightsError(
                f"CLIP weights file {weights} has suffix {weights.suffix!r}; expected one of "
                f"{', '.join(STATE_DICT_SUFFIXES)} (or {EXPECTED_LAYOUT})"
            )
        model_dir, state_file = weights.parent, weights
        name = f"clip:{weights.resolve().parent.name}/{weights.name}"
    clip_config = _read_clip_config(model_dir)
    tokenizer = _load_tokenizer(model_dir)
    if state_file is None:
        model = _load_model_dir(model_dir)
    else:
        model = _load_state_file(state_file, clip_config)
    mean, std = _read_normalisation(model_dir)
    logger.info("loaded %s on %s", name, torch_device)
    return ClipBackend(
        model,
        tokenizer,
        name=name,
        device=torch_device,
        config=config,
        image_mean=mean,
        image_std=std,
    )


def _check_rgb(rgb: Any) -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8:
        raise BadRequestError(
            f"rgb must be a uint8 numpy array, got {type(rgb).__name__} {getattr(rgb, 'dtype', '')}"
        )
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise BadRequestError(f"rgb must have shape (H, W, 3), got {rgb.shape}")


def _read_clip_config(model_dir: Path) -> CLIPConfig:
    config_path = model_dir / CONFIG_FILE
    if not config_path.is_file():
        raise WeightsError(f"{model_dir} has no {CONFIG_FILE}; expected {EXPECTED_LAYOUT}")
    try:
        raw = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{config_path} is not readable JSON ({exc})") from exc
    model_type = raw.get("model_type") if isinstance(raw, dict) else None
    if model_type != CLIPConfig.model_type:
        raise WeightsError(
            f"{config_path} describes model_type {model_type!r}, expected "
            f"{CLIPConfig.model_type!r} (a full CLIP model with text and vision towers)"
        )
    try:
        return CLIPConfig.from_pretrained(model_dir, local_files_only=True)
    except _READ_ERRORS as exc:
        raise WeightsError(f"{config_path} is not a valid CLIP config ({exc})") from exc


def _load_tokenizer(model_dir: Path) -> Any:
    if not any(all((model_dir / f).is_file() for f in files) for files in TOKENIZER_FILE_SETS):
        raise WeightsError(
            f"{model_dir} has no CLIP tokenizer; expected tokenizer.json or vocab.json + "
            "merges.txt (save one with tokenizer.save_pretrained)"
        )
    try:
        return AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
    except _READ_ERRORS as exc:
        raise WeightsError(f"could not read the tokenizer in {model_dir} ({exc})") from exc


def _load_model_dir(model_dir: Path) -> CLIPModel:
    if not any((model_dir / f).is_file() for f in WEIGHTS_FILES):
        raise WeightsError(
            f"{model_dir} has no weights file; expected one of {', '.join(WEIGHTS_FILES)}"
        )
    try:
        loaded: Any = CLIPModel.from_pretrained(
            model_dir, local_files_only=True, dtype=torch.float32, output_loading_info=True
        )
        model, info = loaded
    except _READ_ERRORS as exc:
        raise WeightsError(
            f"could not read the CLIP weights in {model_dir} ({type(exc).__name__}: {exc}); "
            "the file may be truncated or not a CLIPModel checkpoint"
        ) from exc
    missing = sorted(info.get("missing_keys", ()))
    mismatched = sorted(str(k) for k in info.get("mismatched_keys", ()))
    if missing or mismatched:
        raise WeightsError(
            f"the CLIP weights in {model_dir} do not match its config.json: "
            f"{len(missing)} missing tensors {missing[:5]}, {len(mismatched)} of the wrong "
            f"shape {mismatched[:5]}"
        )
    return model


def _load_state_file(state_file: Path, clip_config: CLIPConfig) -> CLIPModel:
    state: Any
    try:
        if state_file.suffix == ".safetensors":
            state = load_safetensors(str(state_file))
        else:
            state = torch.load(state_file, map_location="cpu", weights_only=True)
    except _READ_ERRORS as exc:
        raise WeightsError(
            f"could not read the state dict {state_file} ({type(exc).__name__}: {exc}); "
            "expected a .safetensors or torch.save'd state dict of a transformers CLIPModel"
        ) from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(
            f"{state_file} does not hold a state dict (name -> tensor) of a transformers CLIPModel"
        )
    # Older transformers saved the position_ids buffers; they are rebuilt, never loaded.
    state = {k: v for k, v in state.items() if not k.endswith("position_ids")}
    model = CLIPModel(clip_config)
    expected = set(model.state_dict())
    missing = sorted(expected - set(state))
    unexpected = sorted(set(state) - expected)
    if missing or unexpected:
        hint = (
            " (OpenAI .pt checkpoints must be converted with transformers' "
            "convert_clip_original_pytorch_to_hf.py)"
            if any(k.startswith("visual.") for k in unexpected)
            else ""
        )
        raise WeightsError(
            f"{state_file} does not match the CLIPModel of {state_file.parent / CONFIG_FILE}: "
            f"{len(missing)} missing tensors {missing[:5]}, {len(unexpected)} unexpected "
            f"{unexpected[:5]}{hint}"
        )
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:  # shape mismatches
        raise WeightsError(
            f"{state_file} does not match {state_file.parent / CONFIG_FILE}: {exc}"
        ) from exc
    return model.float()


def _read_normalisation(
    model_dir: Path,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    path = model_dir / PREPROCESSOR_FILE
    if not path.is_file():
        return CLIP_IMAGE_MEAN, CLIP_IMAGE_STD
    try:
        raw = json.loads(path.read_text())
        mean = tuple(float(v) for v in raw.get("image_mean", CLIP_IMAGE_MEAN))
        std = tuple(float(v) for v in raw.get("image_std", CLIP_IMAGE_STD))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, TypeError, ValueError) as exc:
        raise WeightsError(f"{path} is not a readable preprocessor config ({exc})") from exc
    if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
        raise WeightsError(f"{path}: image_mean and image_std must be 3 numbers, std > 0")
    return mean, std  # type: ignore[return-value]
