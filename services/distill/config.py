"""Distill settings: where the demo store lives, which backend's demos it takes, how
`field` retrieves a demo.

Each setting reads a flag, then its environment variable, then the default:

| setting | flag | environment | default |
|---|---|---|---|
| data_dir | `--data-dir` | `LENSDFF_DATA_DIR` | `$LENSDFF_HOME/data` (`~/.lensdff/data`) |
| backend | `--backend` | `LENSDFF_DISTILL_BACKEND` | unset: demos of any backend |
| retrieval | | `LENSDFF_DISTILL_RETRIEVAL` | unset: `DistillConfig.retrieval`, "validated" |

`backend`, if set, is the only vision-language backend whose demos this service stores.
Either way a test cloud is only ever aligned with demos of its own backend (features of
different backends, or of the same network retrained, live in different spaces: the
embedded backend's name carries its weights' digest). `retrieval` is one of
`RETRIEVAL_RULES`: "validated" ranks demos by their validation tallies where there are
any, "language" is the paper's rule.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

from lensdff.shared.config import lensdff_home
from lensdff.shared.messages import RetrievalRule
from lensdff.shared.settings import Settings, load_settings
from pydantic import AfterValidator, BeforeValidator, Field
from pydantic_settings import SettingsConfigDict


def _unset_if_empty(value: Any) -> Any:
    return value or None


class DistillSettings(Settings):
    """The distill service's settings (table in the module docstring)."""

    model_config = SettingsConfigDict(
        **{**Settings.model_config, "env_prefix": "LENSDFF_DISTILL_", "populate_by_name": True}
    )

    # LENSDFF_HOME, only for data_dir's default (lensdff_home's, read from these settings'
    # environment).
    home: Path = Field(default_factory=lambda: lensdff_home({}), validation_alias="LENSDFF_HOME")
    data_dir: Annotated[Path, AfterValidator(Path.expanduser)] = Field(
        default_factory=lambda values: values["home"] / "data", validation_alias="LENSDFF_DATA_DIR"
    )
    backend: Annotated[str | None, BeforeValidator(_unset_if_empty)] = None
    retrieval: RetrievalRule | None = None

    @classmethod
    def from_env(
        cls, args: argparse.Namespace | None = None, env: Mapping[str, str] | None = None
    ) -> DistillSettings:
        """Flags in `args`, then `env` (else os.environ), then the defaults; SettingsError
        (a ValueError) naming a bad variable and the values it takes."""
        return load_settings(cls, env, args)


def add_distill_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("distill")
    group.add_argument("--data-dir", default=None, help="demo store folder [LENSDFF_DATA_DIR]")
    group.add_argument(
        "--backend", default=None, help="accepted vision-language backend [LENSDFF_DISTILL_BACKEND]"
    )
