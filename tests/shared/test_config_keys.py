"""Configuration from environment and flags, and the key-expression layout."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest
from lensdff.shared.config import (
    add_runtime_arguments,
    parse_payload_limits,
    parse_size,
    runtime_settings,
)
from lensdff.shared.keys import KeySpace
from lensdff.shared.verbs import contract, contracts


@pytest.mark.parametrize(
    ("text", "size"),
    [
        ("512", 512),
        ("1KB", 1000),
        ("1MB", 1_000_000),
        ("1MiB", 1_048_576),
        ("2.5kb", 2500),
        ("10 MB", 10_000_000),
        ("1GiB", 1024**3),
    ],
)
def test_parse_size(text: str, size: int) -> None:
    assert parse_size(text) == size


def test_bad_sizes_say_what_a_size_looks_like() -> None:
    with pytest.raises(ValueError, match="examples: 512, 64KB"):
        parse_size("lots")
    with pytest.raises(ValueError, match="verb=SIZE"):
        parse_payload_limits("ping")


def test_flags_override_environment_which_overrides_defaults() -> None:
    parser = argparse.ArgumentParser()
    add_runtime_arguments(parser)
    env = {
        "LENSDFF_PREFIX": "site1/robot2",
        "LENSDFF_WORKERS": "4",
        "LENSDFF_ZENOH_CONNECT": "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447",
        "LENSDFF_MAX_PAYLOAD": "ping=16MB,*=1MB",
    }
    settings = runtime_settings(parser.parse_args(["--workers", "8"]), env)
    assert settings.prefix == "site1/robot2"
    assert settings.workers == 8
    assert settings.zenoh.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert settings.payload_limit("ping", 5) == 16_000_000
    assert settings.payload_limit("grasp", 5) == 1_000_000
    defaults = runtime_settings(None, {})
    assert defaults.zenoh.connect == ["tcp/127.0.0.1:7447"] and defaults.zenoh.mode == "client"
    assert defaults.payload_limit("ping", 5) == 5


@pytest.mark.parametrize(
    ("env", "fragment"),
    [
        (
            {"LENSDFF_ZENOH_MODE": "server"},
            "LENSDFF_ZENOH_MODE='server'.*'client', 'peer' or 'router'",
        ),
        ({"LENSDFF_WORKERS": "many"}, "bad configuration: LENSDFF_WORKERS='many'.*integer"),
        ({"LENSDFF_WORKERS": "nan"}, "LENSDFF_WORKERS='nan'.*integer"),
        ({"LENSDFF_WORKERS": "0"}, "LENSDFF_WORKERS='0'.*greater than or equal to 1"),
        ({"LENSDFF_SHUTDOWN_GRACE_S": "nan"}, "LENSDFF_SHUTDOWN_GRACE_S='nan'.*finite"),
        (
            {"LENSDFF_ZENOH_MULTICAST": "flase"},
            "LENSDFF_ZENOH_MULTICAST='flase'.*true/false, on/off",
        ),
    ],
)
def test_bad_configuration_is_a_clear_error(env: dict[str, str], fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment):
        runtime_settings(None, env)


def test_zenoh_config_carries_endpoints_and_disables_multicast() -> None:
    config = runtime_settings(None, {"LENSDFF_ZENOH_CONNECT": "tcp/1.2.3.4:7447"}).zenoh
    zenoh_config = config.to_zenoh_config()
    assert json.loads(zenoh_config.get_json("connect/endpoints")) == ["tcp/1.2.3.4:7447"]
    assert json.loads(zenoh_config.get_json("scouting/multicast/enabled")) is False


def test_key_layout() -> None:
    keys = KeySpace("site1/robot2")
    assert keys.verb("planner", "grasp") == "site1/robot2/planner/grasp"
    assert keys.verb("distill", "demos/add") == "site1/robot2/distill/demos/add"
    assert keys.liveliness("planner", "abc") == "site1/robot2/alive/planner/abc"
    for bad in ("", "a//b", "lens*", "a/**", "x$y", "/lead"):
        with pytest.raises(ValueError, match="not a valid key part"):
            KeySpace(bad)


def test_every_service_has_health_and_ping_contracts() -> None:
    for service in ("perception", "distill", "planner", "evaluator"):
        assert {"health", "ping"} <= set(contracts(service))
    with pytest.raises(KeyError, match="serves"):
        contract("planner", "fly")
    with pytest.raises(KeyError, match="unknown service"):
        contract("kitchen", "health")


def test_schema_command_prints_every_message() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "lensdff.app.cli", "schema"],
        capture_output=True,
        text=True,
        check=True,
    )
    schemas = json.loads(result.stdout)
    assert {"Observation", "Grasp", "Scene", "Health", "ErrorReply", "PingRequest"} <= set(schemas)
    depth = schemas["Observation"]["properties"]["depth_m"]
    assert depth["x-lensdff-array"] == {"dtype": "<f4", "shape": ["H", "W"], "finite": True}
