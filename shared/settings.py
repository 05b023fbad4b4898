"""One settings mechanism for every process: typed fields read from `LENSDFF_*` variables.

Each process has one settings class (the runtime's in `lensdff.shared.config`, each
service's in `services/<name>/config.py`), a subclass of `Settings` whose fields carry
their type, range and help. `load_settings` reads them, command-line flags first, then
the environment, then the defaults, and turns any bad value into a `SettingsError` that
names the variable and the values it takes:

    LENSDFF_PLANNER_USE_COLLISION='flase': expected a boolean (true/false, on/off, 1/0, yes/no)

Booleans take one vocabulary everywhere (pydantic's: true/false, on/off, 1/0, yes/no,
t/f, y/n); floats refuse `nan` and `inf`; a comma list (`CommaList`) is written
`a,b,c` (empty: none).
"""

from __future__ import annotations

import argparse
import contextvars
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Annotated, Any, TypeVar

from pydantic import BeforeValidator, ValidationError
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

ENV_PREFIX = "LENSDFF_"

BOOLEAN_VALUES = "true/false, on/off, 1/0, yes/no"


def _split_commas(value: Any) -> Any:
    if isinstance(value, str):
        return tuple(part.strip() for part in value.split(",") if part.strip())
    return value


# `a,b,c` in the environment, a list or tuple from code.
CommaList = Annotated[tuple[str, ...], NoDecode, BeforeValidator(_split_commas)]

# The environment the settings classes read: os.environ unless `environment` says otherwise.
_ENVIRONMENT: contextvars.ContextVar[Mapping[str, str] | None] = contextvars.ContextVar(
    "lensdff_settings_environment", default=None
)


class _EnvironmentSource(EnvSettingsSource):
    """pydantic-settings' environment source, reading the mapping `environment` set."""

    def _load_env_vars(self) -> Mapping[str, str | None]:
        env = _ENVIRONMENT.get()
        env = os.environ if env is None else env
        # As pydantic-settings' own source: names case-insensitive, empty values unset.
        return {
            name if self.case_sensitive else name.lower(): value
            for name, value in env.items()
            if not (self.env_ignore_empty and value == "")
        }


class Settings(BaseSettings):
    """Base of every settings class: `LENSDFF_` prefix, finite floats, unknown names ignored
    (the environment holds every process's variables)."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        extra="ignore",
        frozen=True,
        allow_inf_nan=False,
        env_ignore_empty=True,  # VAR= (empty) means unset, as in compose files
        validate_default=True,
    )

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # Flags (passed as init values) win over the environment; no .env or secret files.
        return (init_settings, _EnvironmentSource(settings_cls))

    @classmethod
    def variable(cls, field: str) -> str:
        """The environment variable of `field`, e.g. LENSDFF_PLANNER_USE_COLLISION."""
        alias = cls.model_fields[field].validation_alias
        if isinstance(alias, str):
            return alias
        prefix = cls.model_config.get("env_prefix") or ""
        return f"{prefix}{field}".upper()


class SettingsError(ValueError):
    """A setting with a value its process cannot use; the message names the variable."""


@contextmanager
def environment(env: Mapping[str, str] | None) -> Iterator[None]:
    """Read settings from `env` instead of os.environ inside the block (tests, tools)."""
    token = _ENVIRONMENT.set(env)
    try:
        yield
    finally:
        _ENVIRONMENT.reset(token)


def _describe(cls: type[Settings], error: ValidationError) -> str:
    lines = []
    for item in error.errors():
        field = str(item["loc"][0]) if item["loc"] else ""
        name = cls.variable(field) if field in cls.model_fields else field or cls.__name__
        value = item.get("input")
        message = item["msg"]
        if item["type"] in ("bool_parsing", "bool_type"):
            message = f"expected a boolean ({BOOLEAN_VALUES})"
        elif item["type"] == "finite_number":
            message = "expected a finite number (not nan or inf)"
        shown = f"={value!r}" if isinstance(value, str | int | float) else ""
        lines.append(f"{name}{shown}: {message}")
    return "; ".join(lines)


SettingsT = TypeVar("SettingsT", bound=Settings)


def load_settings(
    cls: type[SettingsT],
    env: Mapping[str, str] | None = None,
    args: argparse.Namespace | None = None,
    **values: Any,
) -> SettingsT:
    """`cls` from `values`, then the flags in `args` that are set (a flag's `dest` is the
    field name), then the environment (`env`, else os.environ), then the defaults.

    Raises `SettingsError` naming every bad variable and what it takes."""
    flags = {
        name: getattr(args, name)
        for name in cls.model_fields
        if args is not None and getattr(args, name, None) is not None
    }
    try:
        with environment(env):
            return cls(**{**flags, **values})
    except ValidationError as error:
        raise SettingsError(_describe(cls, error)) from None
