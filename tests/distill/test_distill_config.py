"""Distill's settings (services/distill/config.py): flags, variables, defaults, and a bad
retrieval rule refused at start, naming the variable and the rules it takes."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from lensdff.distill.config import DistillSettings, add_distill_arguments
from lensdff.distill.service import DistillService
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.messages import RETRIEVAL_RULES
from lensdff.shared.settings import SettingsError
from processes import run_service


def test_the_retrieval_rule_comes_from_the_environment(tmp_path: Path) -> None:
    env = {"LENSDFF_DATA_DIR": str(tmp_path), "LENSDFF_DISTILL_RETRIEVAL": "language"}
    settings = DistillSettings.from_env(env=env)
    assert DistillService(RuntimeSettings(), settings).config.retrieval == "language"
    with pytest.raises(SettingsError, match="LENSDFF_DISTILL_RETRIEVAL='best'"):
        DistillSettings.from_env(env={**env, "LENSDFF_DISTILL_RETRIEVAL": "best"})


def test_a_bogus_retrieval_rule_names_the_variable_and_the_rules() -> None:
    with pytest.raises(SettingsError) as refused:
        DistillSettings.from_env(env={"LENSDFF_DISTILL_RETRIEVAL": "bogus"})
    message = str(refused.value)
    assert "LENSDFF_DISTILL_RETRIEVAL='bogus'" in message
    assert all(f"'{rule}'" in message for rule in RETRIEVAL_RULES), message


def test_the_store_is_under_lensdff_home_unless_a_folder_is_named(tmp_path: Path) -> None:
    home = {"LENSDFF_HOME": str(tmp_path)}
    default = DistillSettings.from_env(env=home)
    assert default.data_dir == tmp_path / "data"
    assert (default.backend, default.retrieval) == (None, None)
    named = DistillSettings.from_env(env={**home, "LENSDFF_DATA_DIR": "~/demos"})
    assert named.data_dir == Path("~/demos").expanduser()
    assert DistillSettings.from_env(env={}).data_dir == Path.home() / ".lensdff" / "data"


def test_flags_win_over_the_environment(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_distill_arguments(parser)
    env = {"LENSDFF_DATA_DIR": str(tmp_path / "env"), "LENSDFF_DISTILL_BACKEND": "clip:env"}
    from_env = DistillSettings.from_env(parser.parse_args([]), env)
    assert (from_env.data_dir, from_env.backend) == (tmp_path / "env", "clip:env")
    args = parser.parse_args(["--data-dir", str(tmp_path / "flag"), "--backend", "clip:flag"])
    from_flags = DistillSettings.from_env(args, env)
    assert (from_flags.data_dir, from_flags.backend) == (tmp_path / "flag", "clip:flag")
    assert DistillSettings.from_env(env={"LENSDFF_DISTILL_BACKEND": ""}).backend is None


def test_the_service_refuses_a_bogus_rule_at_start_before_connecting(tmp_path: Path) -> None:
    """The settings are read before the store is opened or Zenoh is reached: the process
    exits at once (services retry a connection forever, so reaching it would hang)."""
    settings = {"LENSDFF_HOME": str(tmp_path), "LENSDFF_DISTILL_RETRIEVAL": "bogus"}
    started = run_service("distill", settings)
    assert started.returncode == 2, started.stderr
    assert "LENSDFF_DISTILL_RETRIEVAL='bogus'" in started.stderr
    assert not (tmp_path / "data").exists()  # the store was never opened
