"""Feature extraction: the crop each candidate is encoded from, and its per-pixel features.

A candidate's features come from one crop of the view: its box grown by the crop padding
(`padded_box`), encoded by the vision-language backend into dense features in image
coordinates (`encode_boxes`), read at the candidate's pixels (`DenseFeatures.sample`).
Training cuts its crops with the same `padded_box`, so the network learns on what
inference feeds it (docs/method.md, the feature extraction).
"""

from __future__ import annotations

import numpy as np
from lensdff.perception.backend import DenseFeatures, VisionLanguageBackend
from lensdff.perception.tunables import DEFAULT_CONFIG, SegmentConfig

BBox = tuple[int, int, int, int]  # (x0, y0, x1, y1), x1 and y1 exclusive


def padded_box(bbox_xyxy: BBox, height: int, width: int, fraction: float, min_pad_px: int) -> BBox:
    """`bbox_xyxy` grown on each side by max(`fraction` of its larger side, `min_pad_px`),
    clipped to an image of `height` x `width` pixels."""
    x0, y0, x1, y1 = bbox_xyxy
    pad = max(int(min_pad_px), int(round(fraction * max(x1 - x0, y1 - y0))))
    return (max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, width), min(y1 + pad, height))


def mask_box(mask: np.ndarray) -> BBox:
    """The `(x0, y0, x1, y1)` box of a non-empty `(H, W) bool` mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def crop_box(
    bbox_xyxy: BBox, height: int, width: int, config: SegmentConfig = DEFAULT_CONFIG
) -> BBox:
    """The box a candidate is encoded from: `bbox_xyxy` with the segmenter's crop padding."""
    return padded_box(bbox_xyxy, height, width, config.crop_pad_fraction, config.crop_pad_min_px)


def encode_boxes(
    backend: VisionLanguageBackend, rgb: np.ndarray, boxes: list[BBox]
) -> list[DenseFeatures]:
    """Dense features of each box of `rgb (H, W, 3) uint8`, in image coordinates; one
    network batch when the backend offers `encode_crops` (not part of the contract)."""
    encode_crops = getattr(backend, "encode_crops", None)
    if callable(encode_crops):
        return list(encode_crops(rgb, boxes))
    return [backend.encode_crop(rgb, box) for box in boxes]
