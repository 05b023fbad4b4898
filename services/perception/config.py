"""Perception settings: which vision-language backend, its weights, the device, the segmenter.

Each setting reads a flag, then its variable, then the default (`lensdff.shared.settings`):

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
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from lensdff.shared.settings import BOOLEAN_VALUES, Settings, load_settings
from pydantic import Field, field_validator, model_validator

BACKENDS = ("embedded", "clip")

# Below this cosine between the best cluster's pooled feature and the prompt, the object
# counts as not seen in the view (`not_found`, so the caller takes the next view). Each
# backend's features have their own scale of similarities; CLIP's value is unmeasured.
# Chosen by measurement: docs/experiments/2026-12-13-perception-threshold-and-category-check.md.
DEFAULT_THRESHOLDS = {"embedded": 0.15, "clip": 0.15}

# The category check (`lensdff.perception.select.CategoryCheck`): the winner must also look
# like the category the prompt names among the categories the vision model was trained on
# (its vocabulary, `lensdff.perception.vocabulary`); a prompt naming another category is not
# checked. Off for CLIP by default: CLIP is open-vocabulary, and a check against the
# library's names would refuse objects the library does not know. The temperatures are
# those of the prompt's and the winner's softmax over the captions, then the minimum
# agreement.
# Chosen by measurement: docs/experiments/2026-12-13-perception-threshold-and-category-check.md.
CATEGORY_CHECK_DEFAULTS = {"embedded": True, "clip": False}
CATEGORY_TEXT_TEMPERATURE = 0.1
CATEGORY_VISION_TEMPERATURE = 0.04
CATEGORY_MIN_AGREEMENT = 0.03

_DEVICE = re.compile(r"^(cpu|cuda(:\d+)?)$")


class PerceptionConfig(Settings):
    """The perception service's settings (the table in the module docstring); each field's
    variable is LENSDFF_<FIELD>."""

    vl_backend: Literal["embedded", "clip"] = Field(
        "embedded", description=f"vision-language backend: {', '.join(BACKENDS)}"
    )
    vl_weights: Path | None = Field(None, description="weights file or directory of the backend")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:N")
    segmenter: str = Field("geometric", min_length=1, description="prompted segmenter backend")
    select_threshold: float | None = Field(
        None,
        description="minimum prompt similarity of the chosen object (default: the backend's own)",
    )
    category_check: bool | None = Field(
        None,
        description=(
            f"{BOOLEAN_VALUES}: the chosen object must look like the prompt's category, "
            "when the vision model was trained on it (default: on for embedded, off for clip)"
        ),
    )

    @field_validator("vl_weights")
    @classmethod
    def _expand_user(cls, weights: Path | None) -> Path | None:
        return weights.expanduser() if weights is not None else None

    @field_validator("device")
    @classmethod
    def _known_device(cls, device: str) -> str:
        if not _DEVICE.match(device):
            raise ValueError(f"device must be cpu, cuda or cuda:N, not {device!r}")
        return device

    @model_validator(mode="after")
    def _clip_needs_weights(self) -> PerceptionConfig:
        if self.vl_backend == "clip" and self.vl_weights is None:
            raise ValueError(
                "the clip backend needs weights: set LENSDFF_VL_WEIGHTS (or --weights) to a "
                "local CLIP directory (config.json + weights + tokenizer files)"
            )
        return self

    @property
    def backend(self) -> str:
        return self.vl_backend

    @property
    def weights(self) -> Path | None:
        return self.vl_weights

    @property
    def threshold(self) -> float:
        """The not-found threshold: the setting, else the backend's own."""
        if self.select_threshold is not None:
            return self.select_threshold
        return DEFAULT_THRESHOLDS[self.vl_backend]

    @property
    def checks_category(self) -> bool:
        if self.category_check is not None:
            return self.category_check
        return CATEGORY_CHECK_DEFAULTS[self.vl_backend]

    @classmethod
    def from_env(
        cls, args: argparse.Namespace | None = None, env: Mapping[str, str] | None = None
    ) -> PerceptionConfig:
        """Flags in `args`, then `env` (else os.environ), then the defaults; `SettingsError`
        (a ValueError) naming the variable and the values it takes."""
        return load_settings(cls, env, args)


# field -> flag (the flag's `dest` is the field)
_FLAGS = {
    "vl_backend": "--backend",
    "vl_weights": "--weights",
    "device": "--device",
    "segmenter": "--segmenter",
    "select_threshold": "--threshold",
    "category_check": "--category-check",
}


def add_perception_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("perception (each flag also reads its variable)")
    for name, flag in _FLAGS.items():
        help_text = PerceptionConfig.model_fields[name].description
        variable = PerceptionConfig.variable(name)
        metavar = flag.removeprefix("--").replace("-", "_").upper()
        group.add_argument(
            flag, dest=name, default=None, metavar=metavar, help=f"{help_text} [{variable}]"
        )
