"""The planner's settings: LENSDFF_PLANNER_<FIELD> variables, their defaults and ranges,
and a bad value stopping the service at start with a message naming the variable."""

from __future__ import annotations

import numpy as np
import pytest
from lensdff.planner.config import PlannerConfig, PlannerSettings, planner_config
from lensdff.shared.settings import BOOLEAN_VALUES, SettingsError
from processes import run_service

# An endpoint nothing listens on: a service that tried to connect would hang, not exit.


def test_planner_settings_come_from_the_environment_with_errors_naming_the_variable() -> None:
    config = planner_config(
        {
            "LENSDFF_PLANNER_ITERATIONS": "50",
            "LENSDFF_PLANNER_PRESHAPE_OPEN_PRIMITIVES": " pinch, tripod ,",
            "LENSDFF_PLANNER_PRESHAPE_OPEN_RAD": "inf",
            "LENSDFF_PLANNER_INITIAL_PER_GRASP": "1",
            "LENSDFF_PLANNER_MAX_APPROACH_RISE": "inf",
        }
    )
    assert config.max_approach_rise == np.inf and PlannerConfig().max_approach_rise == 0.15
    assert config.iterations == 50
    assert config.initial_per_grasp == 1 and PlannerConfig().initial_per_grasp == 16
    assert config.preshape_open_primitives == ("pinch", "tripod")
    assert config.preshape_open_rad_of("pinch") == np.inf
    none = planner_config({"LENSDFF_PLANNER_PRESHAPE_OPEN_PRIMITIVES": ""})
    assert none.preshape_open_primitives == ()
    with pytest.raises(SettingsError, match="LENSDFF_PLANNER_ITERATIONS='many': .*integer"):
        planner_config({"LENSDFF_PLANNER_ITERATIONS": "many"})
    with pytest.raises(SettingsError, match="LENSDFF_PLANNER_PRESHAPE_OPEN_PRIMITIVES.*'fist'"):
        planner_config({"LENSDFF_PLANNER_PRESHAPE_OPEN_PRIMITIVES": "tripod,fist"})


def test_the_defaults_are_the_settings_defaults() -> None:
    assert planner_config({}) == PlannerConfig()
    for name, item in PlannerSettings.model_fields.items():
        assert getattr(PlannerConfig(), name) == item.default, name


def test_a_boolean_typo_is_refused_naming_the_variable_and_the_values() -> None:
    with pytest.raises(SettingsError) as raised:
        planner_config({"LENSDFF_PLANNER_USE_COLLISION": "flase"})
    assert "LENSDFF_PLANNER_USE_COLLISION='flase'" in str(raised.value)
    assert BOOLEAN_VALUES in str(raised.value)
    assert planner_config({"LENSDFF_PLANNER_USE_COLLISION": "0"}).use_collision is False


@pytest.mark.parametrize(
    ("variable", "takes"),
    [
        ("LENSDFF_PLANNER_ITERATIONS", "integer"),
        ("LENSDFF_PLANNER_LR", "finite number"),
        ("LENSDFF_PLANNER_COLLISION_MARGIN_M", "finite number"),
        ("LENSDFF_PLANNER_MAX_APPROACH_RISE", "number or inf"),  # inf: by energy alone
        ("LENSDFF_PLANNER_PRESHAPE_OPEN_RAD", "number or inf"),  # inf: the open shape
    ],
)
def test_nan_is_refused_naming_the_variable(variable: str, takes: str) -> None:
    with pytest.raises(SettingsError, match=f"{variable}='nan': .*{takes}"):
        planner_config({variable: "nan"})


@pytest.mark.parametrize(
    ("variable", "value"),
    [
        ("LENSDFF_PLANNER_ITERATIONS", "0"),
        ("LENSDFF_PLANNER_INITIAL_PER_GRASP", "0"),
        ("LENSDFF_PLANNER_LR", "0"),
        ("LENSDFF_PLANNER_MAX_APPROACH_RISE", "-2"),
        ("LENSDFF_PLANNER_PRESHAPE_OPEN_RAD", "-0.1"),
        ("LENSDFF_PLANNER_COLLISION_WEIGHT", "inf"),
    ],
)
def test_values_out_of_range_are_refused(variable: str, value: str) -> None:
    with pytest.raises(SettingsError, match=f"{variable}='{value}'"):
        planner_config({variable: value})


@pytest.mark.parametrize(
    ("variable", "value", "takes"),
    [
        ("LENSDFF_PLANNER_USE_COLLISION", "flase", BOOLEAN_VALUES),
        ("LENSDFF_WORKERS", "nan", "integer"),
    ],
)
def test_the_service_stops_at_start_on_a_bad_setting(variable: str, value: str, takes: str) -> None:
    # A service that got as far as its session would retry forever: the timeout fails it.
    done = run_service("planner", {variable: value}, timeout_s=60)
    assert done.returncode != 0
    assert f"{variable}='{value}'" in done.stderr and takes in done.stderr, done.stderr
