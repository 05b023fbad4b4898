"""Perception settings: flags, variables, defaults, cross-field checks, errors that name the
variable, and a service that stops at start on a bad value."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from lensdff.perception.config import (
    DEFAULT_THRESHOLDS,
    PerceptionConfig,
    add_perception_arguments,
)
from lensdff.shared.settings import SettingsError
from processes import run_service


def test_the_category_check_setting() -> None:
    assert PerceptionConfig.from_env(env={}).checks_category  # embedded: on
    assert not PerceptionConfig(vl_backend="clip", vl_weights=Path("w")).checks_category
    assert not PerceptionConfig.from_env(env={"LENSDFF_CATEGORY_CHECK": "off"}).checks_category
    clip_on = {
        "LENSDFF_VL_BACKEND": "clip",
        "LENSDFF_VL_WEIGHTS": "w",
        "LENSDFF_CATEGORY_CHECK": "on",
    }
    assert PerceptionConfig.from_env(env=clip_on).checks_category
    with pytest.raises(ValueError, match="LENSDFF_CATEGORY_CHECK='maybe': expected a boolean"):
        PerceptionConfig.from_env(env={"LENSDFF_CATEGORY_CHECK": "maybe"})


def test_defaults_and_variables() -> None:
    default = PerceptionConfig.from_env(env={})
    assert (default.backend, default.weights, default.device, default.segmenter) == (
        "embedded",
        None,
        "cpu",
        "geometric",
    )
    assert default.threshold == DEFAULT_THRESHOLDS["embedded"]
    config = PerceptionConfig.from_env(
        env={
            "LENSDFF_VL_BACKEND": "clip",
            "LENSDFF_VL_WEIGHTS": "~/clip",
            "LENSDFF_DEVICE": "cuda:1",
            "LENSDFF_SEGMENTER": "sam",
            "LENSDFF_SELECT_THRESHOLD": "0.25",
            "LENSDFF_CATEGORY_CHECK": "on",
        }
    )
    assert config.backend == "clip" and config.weights == Path("~/clip").expanduser()
    assert (config.device, config.segmenter, config.threshold) == ("cuda:1", "sam", 0.25)
    assert config.checks_category


def test_flags_win_over_the_environment() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    add_perception_arguments(parser)
    args = parser.parse_args(["--threshold", "0.3", "--category-check", "off", "--device", "cuda"])
    config = PerceptionConfig.from_env(args, env={"LENSDFF_SELECT_THRESHOLD": "0.1"})
    assert (config.threshold, config.checks_category, config.device) == (0.3, False, "cuda")


@pytest.mark.parametrize(
    ("env", "message"),
    [
        ({"LENSDFF_CATEGORY_CHECK": "flase"}, r"LENSDFF_CATEGORY_CHECK='flase'.*true/false"),
        ({"LENSDFF_SELECT_THRESHOLD": "nan"}, r"LENSDFF_SELECT_THRESHOLD='nan'.*finite"),
        ({"LENSDFF_SELECT_THRESHOLD": "inf"}, r"LENSDFF_SELECT_THRESHOLD='inf'.*finite"),
        ({"LENSDFF_VL_BACKEND": "clip"}, r"clip backend needs weights.*LENSDFF_VL_WEIGHTS"),
        ({"LENSDFF_VL_BACKEND": "sam"}, r"LENSDFF_VL_BACKEND='sam'.*'embedded' or 'clip'"),
        ({"LENSDFF_DEVICE": "gpu"}, r"LENSDFF_DEVICE='gpu'.*cpu, cuda or cuda:N"),
    ],
)
def test_bad_values_name_the_variable_and_what_it_takes(env: dict[str, str], message: str) -> None:
    with pytest.raises(SettingsError, match=message):
        PerceptionConfig.from_env(env=env)


def test_the_service_stops_at_start_on_a_typo() -> None:
    """Settings are read before any model loads or Zenoh opens: a typo'd boolean stops the
    process at once, with the variable named on stderr."""
    started = time.monotonic()
    done = run_service(
        "perception", {"LENSDFF_CATEGORY_CHECK": "flase", "LENSDFF_CONNECT_TIMEOUT_S": "1"}
    )
    elapsed_s = time.monotonic() - started
    assert done.returncode != 0
    assert "LENSDFF_CATEGORY_CHECK='flase'" in done.stderr, done.stderr
    assert "loaded" not in done.stderr  # no model was loaded
    assert elapsed_s < 60, elapsed_s
