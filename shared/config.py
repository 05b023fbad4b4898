"""Runtime configuration shared by every process: Zenoh connection and service limits.

Every setting comes from an environment variable (so containers are configured by
environment only) and can be overridden by a command-line flag of the same name:
`LENSDFF_ZENOH_CONNECT` / `--connect`. `ENV` below is the one list of them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from lensdff.shared.keys import DEFAULT_PREFIX

DEFAULT_ROUTER_PORT = 7447
DEFAULT_ROUTER_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"
DEFAULT_MAX_PAYLOAD_BYTES = 64 * 1024 * 1024


def lensdff_home(env: Mapping[str, str] | None = None) -> Path:
    """Where the command line and the services keep their state: `$LENSDFF_HOME`, else
    `~/.lensdff` (the stack's run directory, the demo store, remembered demo failures)."""
    env = os.environ if env is None else env
    return Path(env.get("LENSDFF_HOME") or Path.home() / ".lensdff")


# name -> (flag, help); the environment variable is LENSDFF_<NAME>.
ENV: dict[str, tuple[str, str]] = {
    "PREFIX": ("--prefix", f"key-expression prefix (default {DEFAULT_PREFIX})"),
    "ZENOH_MODE": ("--mode", "zenoh session mode: client (default), peer or router"),
    "ZENOH_CONNECT": (
        "--connect",
        f"comma-separated endpoints to connect to (default {DEFAULT_ROUTER_ENDPOINT} "
        "in client mode)",
    ),
    "ZENOH_LISTEN": ("--listen", "comma-separated endpoints to listen on"),
    "ZENOH_MULTICAST": ("--multicast", "1 to enable multicast scouting (default 0)"),
    "ZENOH_CONFIG": ("--zenoh-config", "a zenoh JSON5 config file applied first (TLS, auth)"),
    "CONNECT_TIMEOUT_S": (
        "--connect-timeout-s",
        "give up opening the session after this long; 0 retries forever (services' default)",
    ),
    "WORKERS": ("--workers", "worker threads per service (default 2)"),
    "QUEUE_SIZE": ("--queue-size", "requests waiting beyond the busy workers (default 16)"),
    "MAX_PAYLOAD": (
        "--max-payload",
        "payload limits per verb, e.g. 'ping=16MB,*=64MB' (oversize is refused undecoded)",
    ),
    "SHUTDOWN_GRACE_S": ("--shutdown-grace-s", "time in-flight requests get on SIGTERM"),
    "LOG_LEVEL": ("--log-level", "DEBUG, INFO (default), WARNING"),
}

_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kKmMgG]i?[bB]?|[bB])?\s*$")
_UNITS = {"": 1, "b": 1, "k": 1000, "m": 1000**2, "g": 1000**3}


def parse_size(text: str) -> int:
    """'1MB' -> 1_000_000, '1MiB' -> 1_048_576, '512' -> 512."""
    match = _SIZE.match(text)
    if not match:
        raise ValueError(f"{text!r} is not a size (examples: 512, 64KB, 1MB, 1MiB)")
    number, unit = match.groups()
    unit = (unit or "").lower()
    scale = 1024 ** " kmg".index(unit[0]) if "i" in unit else _UNITS[unit[:1]]
    return int(float(number) * scale)


def parse_payload_limits(text: str) -> dict[str, int]:
    limits: dict[str, int] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        verb, sep, size = item.partition("=")
        if not sep:
            raise ValueError(f"max payload entry {item!r} must look like verb=SIZE")
        limits[verb.strip()] = parse_size(size)
    return limits


def _split(text: str | None) -> list[str]:
    return [part.strip() for part in (text or "").split(",") if part.strip()]


@dataclass
class ZenohSettings:
    mode: str = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    multicast: bool = False
    config_file: str | None = None
    connect_timeout_s: float = 10.0  # 0: retry forever

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ValueError(f"zenoh mode must be client, peer or router, not {self.mode!r}")
        if self.mode == "client" and not self.connect:
            self.connect = [DEFAULT_ROUTER_ENDPOINT]

    def to_zenoh_config(self) -> zenoh.Config:
        config = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.listen:
            config.insert_json5("listen/endpoints", json.dumps(self.listen))
        # Explicit endpoints by default: multicast scouting does not cross a Docker bridge
        # and would let unrelated stacks on one LAN find each other.
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        return config


@dataclass
class RuntimeSettings:
    """Everything a process needs to join the system, and a service's serving limits."""

    prefix: str = DEFAULT_PREFIX
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    workers: int = 2
    queue_size: int = 16
    max_payload: dict[str, int] = field(default_factory=dict)
    shutdown_grace_s: float = 10.0
    log_level: str = "INFO"

    def payload_limit(self, verb: str, default: int) -> int:
        return self.max_payload.get(verb, self.max_payload.get("*", default))


def add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("runtime (each flag also reads LENSDFF_<NAME>)")
    for name, (flag, help_text) in ENV.items():
        group.add_argument(flag, dest=name.lower(), default=None, help=help_text)


def runtime_settings(
    args: argparse.Namespace | None = None,
    env: Mapping[str, str] | None = None,
    *,
    connect_timeout_s: float = 10.0,
) -> RuntimeSettings:
    """Settings from flags, then LENSDFF_* environment variables, then defaults."""
    env = os.environ if env is None else env

    def get(name: str) -> str | None:
        flag_value = getattr(args, name.lower(), None) if args is not None else None
        return flag_value if flag_value is not None else env.get(f"LENSDFF_{name}")

    try:
        zenoh_settings = ZenohSettings(
            mode=get("ZENOH_MODE") or "client",
            connect=_split(get("ZENOH_CONNECT")),
            listen=_split(get("ZENOH_LISTEN")),
            multicast=(get("ZENOH_MULTICAST") or "0").lower() in ("1", "true", "yes"),
            config_file=get("ZENOH_CONFIG"),
            connect_timeout_s=float(get("CONNECT_TIMEOUT_S") or connect_timeout_s),
        )
        settings = RuntimeSettings(
            prefix=get("PREFIX") or DEFAULT_PREFIX,
            zenoh=zenoh_settings,
            workers=int(get("WORKERS") or 2),
            queue_size=int(get("QUEUE_SIZE") or 16),
            max_payload=parse_payload_limits(get("MAX_PAYLOAD") or ""),
            shutdown_grace_s=float(get("SHUTDOWN_GRACE_S") or 10.0),
            log_level=(get("LOG_LEVEL") or "INFO").upper(),
        )
    except ValueError as error:
        raise ValueError(f"bad configuration: {error}") from None
    if settings.workers < 1 or settings.queue_size < 0:
        raise ValueError("bad configuration: workers must be >= 1 and queue size >= 0")
    return settings
