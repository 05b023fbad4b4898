"""The evaluator's settings: every protocol constant from `TrialProtocol`, each overridable
by LENSDFF_EVAL_<FIELD>; bad values stop the process at start, naming the variable."""

from __future__ import annotations

import dataclasses
import os
import time

import pytest
from lensdff.evaluator.config import FIXED_PROTOCOL_FIELDS, EvaluatorSettings, TrialProtocol
from lensdff.shared.settings import SettingsError, load_settings
from processes import run_service


def test_protocol_constants_come_from_one_config() -> None:
    config = load_settings(
        EvaluatorSettings, {"LENSDFF_EVAL_WORKERS": "2", "LENSDFF_EVAL_HOLD_DURATION_S": "2.5"}
    )
    assert config.workers == 2 and config.protocol.hold_duration_s == 2.5
    assert config.protocol.time_step_s == pytest.approx(1 / 240)


def test_every_protocol_field_but_the_buckets_is_a_setting_with_its_default() -> None:
    protocol_fields = {item.name for item in dataclasses.fields(TrialProtocol)}
    assert set(EvaluatorSettings.model_fields) == protocol_fields - FIXED_PROTOCOL_FIELDS | {
        "workers"
    }
    config = load_settings(EvaluatorSettings, {})
    assert config.protocol == TrialProtocol()
    assert config.workers == (os.cpu_count() or 1)
    assert EvaluatorSettings.variable("hold_duration_s") == "LENSDFF_EVAL_HOLD_DURATION_S"
    # The buckets are the paper's: no variable changes them.
    assert load_settings(EvaluatorSettings, {"LENSDFF_EVAL_BUCKETS_S": "1"}).protocol == (
        TrialProtocol()
    )


@pytest.mark.parametrize(
    ("variable", "value"),
    [("LENSDFF_EVAL_HOLD_DURATION_S", "nan"), ("LENSDFF_EVAL_WORKERS", "many")],
)
def test_bad_values_are_settings_errors_naming_the_variable(variable: str, value: str) -> None:
    with pytest.raises(SettingsError, match=variable):
        load_settings(EvaluatorSettings, {variable: value})


@pytest.mark.parametrize(
    ("variable", "value"),
    [("LENSDFF_EVAL_HOLD_DURATION_S", "nan"), ("LENSDFF_EVAL_WORKERS", "many")],
)
def test_the_service_stops_at_start_on_a_bad_value(variable: str, value: str) -> None:
    """Settings are read before the Zenoh session opens: with no router to reach (the
    service would retry forever), it still exits at once, naming the variable."""
    started = time.monotonic()
    done = run_service("evaluator", {variable: value}, timeout_s=60)
    assert done.returncode != 0
    assert variable in done.stderr
    assert time.monotonic() - started < 30
