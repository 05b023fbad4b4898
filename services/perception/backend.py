"""The vision-language backend contract: text and pixels mapped into one feature space.

A backend is chosen by name (`LENSDFF_VL_BACKEND`, default "embedded"). Every backend maps
prompts and image pixels into the same D-dimensional space, unit-normalised, so a pixel's
cosine with a prompt says how well the prompt describes it. Callers (segmentation, the
perception service) depend only on this module, never on one backend's internals.

Frames and shapes:
- `rgb`: uint8 (H, W, 3), image rows top to bottom.
- pixel coordinates `uv`: (N, 2) float or int, u = column, v = row, in the full image.
- feature grids: float32 (h, w, D); grid cell (i, j) centred on image pixel
  (u, v) = (x0 + (j + 0.5) * scale_x - 0.5, y0 + (i + 0.5) * scale_y - 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class DenseFeatures:
    """Unit-normalised features on a grid that covers a rectangle of the image.

    `grid` (h, w, D) float32 covers image pixels [x0, x0 + w*scale_x) x [y0, y0 + h*scale_y):
    a whole image at a stride (x0 = y0 = 0, scale = stride), or a resized crop.
    """

    grid: np.ndarray  # (h, w, D) float32, unit norm per cell
    x0: float = 0.0
    y0: float = 0.0
    scale_x: float = 1.0
    scale_y: float = 1.0

    @property
    def dim(self) -> int:
        return int(self.grid.shape[2])

    def sample(self, uv: np.ndarray) -> np.ndarray:
        """Bilinear features at image pixels `uv` (N, 2) -> (N, D) float32, unit norm.

        Pixels outside the covered rectangle take the nearest edge cell.
        """
        h, w, _ = self.grid.shape
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        gx = (uv[:, 0] + 0.5 - self.x0) / self.scale_x - 0.5
        gy = (uv[:, 1] + 0.5 - self.y0) / self.scale_y - 0.5
        gx = np.clip(gx, 0.0, w - 1.0)
        gy = np.clip(gy, 0.0, h - 1.0)
        x_lo = np.floor(gx).astype(np.int64)
        y_lo = np.floor(gy).astype(np.int64)
        x_hi = np.minimum(x_lo + 1, w - 1)
        y_hi = np.minimum(y_lo + 1, h - 1)
        fx = (gx - x_lo)[:, None].astype(np.float32)
        fy = (gy - y_lo)[:, None].astype(np.float32)
        g = self.grid
        top = g[y_lo, x_lo] * (1 - fx) + g[y_lo, x_hi] * fx
        bottom = g[y_hi, x_lo] * (1 - fx) + g[y_hi, x_hi] * fx
        out = top * (1 - fy) + bottom * fy
        return normalize(out)

    def upsample(self, height: int, width: int) -> np.ndarray:
        """Features for every pixel of a (height, width) image -> (H, W, D) float32."""
        v, u = np.mgrid[0:height, 0:width]
        uv = np.stack([u.ravel(), v.ravel()], axis=1)
        return self.sample(uv).reshape(height, width, self.dim)


@runtime_checkable
class VisionLanguageBackend(Protocol):
    """What every vision-language backend provides."""

    name: str  # stable id stored with demos: demos from another backend are refused
    feature_dim: int  # D
    device: str  # "cpu" or "cuda[:i]"
    # Optional, not checked here: `vocabulary`, the categories a trained backend knows
    # (`lensdff.perception.vocabulary.trained_vocabulary`; None: open vocabulary).

    def encode_text(self, prompts: list[str]) -> np.ndarray:
        """Prompts -> (n, D) float32, unit norm."""
        ...

    def encode_image(self, rgb: np.ndarray) -> DenseFeatures:
        """A whole image (H, W, 3) uint8 -> features at the backend's stride."""
        ...

    def encode_crop(self, rgb: np.ndarray, box_xyxy: tuple[int, int, int, int]) -> DenseFeatures:
        """Features of the crop [x0, x1) x [y0, y1) of `rgb`, placed in image coordinates.

        The crop is what the paper feeds CLIP: the segmented object's box. `sample()` on
        the result takes full-image pixel coordinates.
        """
        ...


def normalize(x: np.ndarray, axis: int = -1, eps: float = 1e-8) -> np.ndarray:
    """Unit-normalise along `axis`; zero vectors stay zero."""
    x = np.asarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(norm, eps)


def load_backend(
    name: str, weights: Path | None = None, device: str = "cpu"
) -> VisionLanguageBackend:
    """The backend `name` ("embedded" or "clip") with its weights on `device`.

    `embedded` without `weights` loads the weights shipped in this package; `clip` needs a
    local CLIP directory or file. Missing or unreadable weights raise `WeightsError`
    (an `UnavailableError`) naming the path and what was expected.
    """
    if name == "embedded":
        from lensdff.perception.embedded import load_embedded_backend

        return load_embedded_backend(weights, device=device)
    if name == "clip":
        from lensdff.perception.clip import load_clip_backend

        if weights is None:
            raise ValueError("the clip backend needs a weights directory or file")
        return load_clip_backend(weights, device=device)
    raise ValueError(f"unknown vision-language backend {name!r}; choose embedded or clip")
