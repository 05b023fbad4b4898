"""Perception settings: which vision-language backend, its weights, the device, the segmenter.

Each setting reads a flag, then `LENSDFF_<NAME>`, then the default:

| setting | flag | environment | default |
|---|---|---|---|
| backend | `--backend` | `LENSDFF_VL_BACKEND` | `embedded` (shipped MiniLM-aligned CNN) |
| weights | `--weights` | `LENSDFF_VL_WEIGHTS` | shipped weights (embedded); needed for `clip` |
| device | `--device` | `LENSDFF_DEVICE` | `cpu` (`cuda`, `cuda:1`, ...) |
| segmenter | `--segmenter` | `LENSDFF_SEGMENTER` | `geometric` |
| threshold | `--threshold` | `LENSDFF_SELECT_THRESHOLD` | the backend's own (below) |
| category check | `--category-check` | `LENSDFF_CATEGORY_CHECK` | on (embedded), off (clip) |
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
# (the best cluster of a view always resembles some prompt), which the category check
# below halves. CLIP's value is unmeasured (no weights here).
DEFAULT_THRESHOLDS = {"embedded": 0.15, "clip": 0.15}

# The category check (`segment.CategoryCheck`): the winner must also look like the
# category the prompt names among the object library's names. Embedded, on held-out
# scenes at threshold 0.15 (the winning candidate of each prompt scored offline; seeds
# 1-30: 89 views, 178 named, 64 paraphrase, 1780 absent-object prompts, "the {name}" for
# every category not in the scene; seeds 31-80 in brackets, 150 views):
#   check                         named found     paraphrase found  absent object accepted
#   off                           92.7 (95.3) %   82.8 (87.0) %     40.0 (36.7) %
#   text 0.1, vision 0.04, 0.03   92.7 (95.3) %   82.8 (87.0) %     18.0 (17.6) %
#   text 0.1, vision 0.02, 0.03   90.4 (94.7) %   81.2 (87.0) %      9.8 (9.6) %
# (temperatures of the prompt's and the winner's softmax over the captions, minimum
# agreement; the named figures here score the winning cluster before parts are merged).
# The first setting, the default, costs nothing on present objects; through
# benchmarks/perception.py (seeds 1-30, the whole `segment`): named 96.6 %, paraphrase
# 85.9 % (as without the check), absent accepted 18.0 % (40.0 % without). Since pieces
# split at a thin junction are joined (`SegmentConfig.join_gap_m`), the same benchmark
# gives named 98.3 %, paraphrase 89.1 %, absent 17.9 % (docs/benchmark.md); with the merge
# and winner rules that use it (`SegmentConfig.merge_same_category`,
# `select_agreement_ratio`), 98.3 %, 89.1 %, 18.4 %. CLIP's is off by
# default: CLIP is open-vocabulary, and a check against the library's names would refuse
# objects the library does not know.
CATEGORY_CHECK_DEFAULTS = {"embedded": True, "clip": False}
CATEGORY_TEXT_TEMPERATURE = 0.1
CATEGORY_VISION_TEMPERATURE = 0.04
CATEGORY_MIN_AGREEMENT = 0.03

_SWITCH = {"on": True, "1": True, "true": True, "off": False, "0": False, "false": False}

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
    "category_check": (
        "--category-check",
        "LENSDFF_CATEGORY_CHECK",
        "on/off: the chosen object must look like the prompt's library category "
        "(default: on for embedded, off for clip)",
    ),
}


@dataclass(frozen=True)
class PerceptionConfig:
    backend: str = "embedded"
    weights: Path | None = None
    device: str = "cpu"
    segmenter: str = "geometric"
    threshold: float | None = None
    category_check: bool | None = None  # None: the backend's default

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

    @property
    def checks_category(self) -> bool:
        if self.category_check is not None:
            return self.category_check
        return CATEGORY_CHECK_DEFAULTS[self.backend]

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
        category_check = get("category_check")
        if category_check is not None and category_check.lower() not in _SWITCH:
            raise ValueError(
                f"LENSDFF_CATEGORY_CHECK / --category-check must be on or off, "
                f"not {category_check!r}"
            )
        return cls(
            backend=get("backend") or cls.backend,
            weights=Path(weights).expanduser() if weights else None,
            device=get("device") or cls.device,
            segmenter=get("segmenter") or cls.segmenter,
            threshold=float(threshold) if threshold is not None else None,
            category_check=_SWITCH[category_check.lower()] if category_check is not None else None,
        )


def add_perception_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("perception (each flag also reads its variable)")
    for name, (flag, variable, help_text) in _SETTINGS.items():
        group.add_argument(flag, dest=name, default=None, help=f"{help_text} [{variable}]")
