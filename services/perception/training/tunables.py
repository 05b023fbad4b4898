"""Every tunable of the crop encoder's training: data generation, optimisation, evaluation."""

from __future__ import annotations

from dataclasses import dataclass

# Scene seeds at or above this are training data (`lensdff.perception.evaluation`, where
# the held-out protocol lives, defines it).
from lensdff.perception.evaluation import TRAINING_SEED_MIN

CAPTION_VERSION = "captions-v1"


@dataclass(frozen=True)
class TrainingConfig:
    """Every tunable of data generation, training and the held-out evaluation."""

    n_scenes: int = 330  # training scenes, seeds TRAINING_SEED_MIN + seed * 10_000 + k
    views_per_scene: int = 4  # 1 wrist view, 1 demo view, 2 random orbits of a target
    paddings_per_object: int = 2  # crops per visible object, each with its own padding
    # Crop padding on each side: max(a fraction of the box's larger side, some pixels), drawn
    # around the segmenter's default (10 %, at least 8 px) so any nearby setting is in range.
    padding_range: tuple[float, float] = (0.04, 0.30)
    min_pad_px_range: tuple[int, int] = (3, 14)
    min_object_px: int = 60  # an object needs this many visible pixels (640x480) to count
    min_part_cells: float = 1.0  # a part needs this much grid-cell area to be pooled
    orbit_elevation_deg: tuple[float, float] = (30.0, 80.0)
    orbit_distance_scale: tuple[float, float] = (0.85, 1.4)
    workers: int = 2
    epochs: int = 8
    batch_views: int = 32  # a batch holds whole views (about 3 objects each)
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    temperature: float = 0.05  # InfoNCE (docs/method.md)
    part_loss_weight: float = 1.0
    minutes: float = 22.0  # wall-clock budget for data + training (evaluation not counted)
    eval_scenes: int = 40  # held-out 3-object scenes, seeds 1..eval_scenes
    eval_part_objects: int = 20  # held-out mugs and as many hammers, seeds 50_001..
    eval_part_seed0: int = 50_001
    eval_padding_fraction: float = 0.10  # the segmenter's default crop padding
    eval_min_pad_px: int = 8


TRAINING = TrainingConfig()

__all__ = ["CAPTION_VERSION", "TRAINING", "TRAINING_SEED_MIN", "TrainingConfig"]
