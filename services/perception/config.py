"""Perception settings: which vision-language backend, its weights, the device, the segmenter.

Each setting reads a flag, then `LENSDFF_<NAME>`, then the default:

| setting | flag | environment | default |
|---|---|---|---|
| backend | `--backend` | `LENSDFF_VL_BACKEND` | `embedded` (shipped MiniLM-aligned CNN) |
| weights | `--weights` | `LENSDFF_VL_WEIGHTS` | shipped weights (embedded); needed for `clip` |
| device | `--device` | `LENSDFF_DEVICE` | `cpu` (`cuda`, `cuda:1`, ...) |
| segmenter | `--segmenter` | `LENSDFF_SEGMENTER` | `geometric` |
| threshold | `--threshold` | `LENSDFF_SELECT_THRESHOLD` | the backend's own (below) |
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

BACKENDS = ("embedded", "clip")

# Below this cosine between the best cluster's pooled feature and the prompt, the object
# counts as not seen in the view (`not_found`, so the caller takes the next view). Each
# backend's features have their own scale of similarities. Embedded, measured on held-out
# scenes (benchmarks/perception.py, 30 scenes; 60 prompts naming an absent object):
#   threshold  named found  paraphrase found  absent object accepted
#   0.10       97.2 %       93.8 %            50 %
#   0.15       96.6 %       85.9 %            35 %
#   0.20       96.6 %       68.8 %            22 %
# 0.15 keeps paraphrases above the 75 % target; absent objects are often still "found"
# (the best cluster of a view always resembles some prompt), so a wrong view is not
# reliably skipped. CLIP's value is unmeasured (no weights here).
DEFAULT_THRESHOLDS = {"embedded": 0.15, "clip": 0.15}

_SETTINGS = {
    # name -> (flag, environment variable, help)
    "backend": (
        "--backend",
        "LENSDFF_VL_BACKEND",
        f"vision-language backend: {', '.join(BACKENDS)}",
    ),
    "weights": ("--weights", "LENSDFF_VL_WEIGHTS", "weights file or directory of the backend"),
    "device": ("--device", "LENSDFF_DEVICE", "torch device: cpu, cuda, cuda:N"),
    "segmenter": ("--segmenter", "LENSDFF_SEGMENTER", "prompted segmenter backend"),
    "threshold": (
        "--threshold",
        "LENSDFF_SELECT_THRESHOLD",
        "minimum prompt similarity of the chosen object (default: the backend's own)",
    ),
}


@dataclass(frozen=True)
class PerceptionConfig:
    backend: str = "embedded"
    weights: Path | None = None
    device: str = "cpu"
    segmenter: str = "geometric"
    threshold: float | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(
                f"unknown vision-language backend {self.backend!r}; choose one of "
                f"{', '.join(BACKENDS)}"
            )
        if self.backend == "clip" and self.weights is None:
            raise ValueError(
                "the clip backend needs weights: set LENSDFF_VL_WEIGHTS (or --weights) to a "
                "local CLIP directory (config.json + weights + tokenizer files)"
            )
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"device must be cpu, cuda or cuda:N, not {self.device!r}")

    @property
    def select_threshold(self) -> float:
        return self.threshold if self.threshold is not None else DEFAULT_THRESHOLDS[self.backend]

    @classmethod
    def from_env(
        cls, args: argparse.Namespace | None = None, env: dict[str, str] | None = None
    ) -> PerceptionConfig:
        env = dict(os.environ) if env is None else env

        def get(name: str) -> str | None:
            value = getattr(args, name, None) if args is not None else None
            return value if value is not None else env.get(_SETTINGS[name][1]) or None

        threshold = get("threshold")
        weights = get("weights")
        return cls(
            backend=get("backend") or cls.backend,
            weights=Path(weights).expanduser() if weights else None,
            device=get("device") or cls.device,
            segmenter=get("segmenter") or cls.segmenter,
            threshold=float(threshold) if threshold is not None else None,
        )


def add_perception_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("perception (each flag also reads its variable)")
    for name, (flag, variable, help_text) in _SETTINGS.items():
        group.add_argument(flag, dest=name, default=None, help=f"{help_text} [{variable}]")
