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
from typing import Annotated, Literal

import zenoh
from lensdff.shared.keys import DEFAULT_PREFIX
from lensdff.shared.settings import CommaList, Settings, SettingsError, load_settings
from pydantic import BeforeValidator, Field
from pydantic_settings import NoDecode

DEFAULT_ROUTER_PORT = 7447
DEFAULT_ROUTER_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"

# Zenoh's cap on one message (`transport/link/rx/max_message_size`, default 1 GiB): a
# received message is reassembled up to this size, and dropped past it, before any
# service sees it. Every session of the stack sets it to the largest per-verb payload
# limit (shared/verbs.py) plus room for the rest of the message (key, encoding, the
# attachment of at most 1 KiB): a 64 MiB payload with a 1 KiB attachment plus 60 KiB more
# still passed under the 64 KiB here (docs/experiments/2026-12-24-http-writes.md). The
# router configs in docker/zenoh/ carry the same number (tests/deploy/test_static.py).
MESSAGE_HEADROOM_BYTES = 64 * 1024
ZENOH_DEFAULT_MAX_MESSAGE_SIZE = 1 << 30
MAX_MESSAGE_SIZE_KEY = "transport/link/rx/max_message_size"


def largest_payload_limit(max_payload: Mapping[str, int] | None = None) -> int:
    """The largest payload limit of any verb: the contracts' defaults, or an operator's
    LENSDFF_MAX_PAYLOAD entries where they are larger."""
    from lensdff.shared.verbs import SERVICE_VERBS, contracts  # verbs imports messages

    limits = [c.max_payload_bytes for s in SERVICE_VERBS for c in contracts(s).values()]
    return max([*limits, *(max_payload or {}).values()])


def max_message_size(max_payload: Mapping[str, int] | None = None) -> int:
    """Zenoh's `max_message_size` for the stack's sessions (see MESSAGE_HEADROOM_BYTES)."""
    return largest_payload_limit(max_payload) + MESSAGE_HEADROOM_BYTES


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
    "ZENOH_MULTICAST": ("--multicast", "true to enable multicast scouting (default false)"),
    "ZENOH_CONFIG": ("--zenoh-config", "a zenoh JSON5 config file applied first (TLS, auth)"),
    "CONNECT_TIMEOUT_S": (
        "--connect-timeout-s",
        "give up opening the session after this long; 0 retries forever (services' default)",
    ),
    "WORKERS": ("--workers", "worker threads per service (default 2)"),
    "QUEUE_SIZE": ("--queue-size", "requests waiting beyond the busy workers (default 16)"),
    "MAX_PAYLOAD": (
        "--max-payload",
        "payload limits per verb, e.g. 'ping=16MiB,*=64MiB' (oversize is refused undecoded)",
    ),
    "SHUTDOWN_GRACE_S": ("--shutdown-grace-s", "time in-flight requests get on SIGTERM"),
    "DEBUG_PING_DELAY_S": (
        "--debug-ping-delay-s",
        "debugging: grant ping delays up to this many seconds (default 0: the 1 s cap)",
    ),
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
    # Zenoh's message cap; None: `max_message_size()`. A config file that names another
    # value than zenoh's default keeps it.
    max_message_size: int | None = None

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
        if json.loads(config.get_json(MAX_MESSAGE_SIZE_KEY)) == ZENOH_DEFAULT_MAX_MESSAGE_SIZE:
            size = self.max_message_size or max_message_size()
            config.insert_json5(MAX_MESSAGE_SIZE_KEY, json.dumps(size))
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
    # Longest `ping` delay granted beyond verbs.PING_DELAY_CAP_S (0: none); debugging only.
    debug_ping_delay_s: float = 0.0

    def payload_limit(self, verb: str, default: int) -> int:
        return self.max_payload.get(verb, self.max_payload.get("*", default))


def add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("runtime (each flag also reads LENSDFF_<NAME>)")
    for name, (flag, help_text) in ENV.items():
        group.add_argument(flag, dest=name.lower(), default=None, help=help_text)


def _payload_limits(value: object) -> object:
    return parse_payload_limits(value) if isinstance(value, str) else value


class RuntimeEnv(Settings):
    """The runtime's variables as typed fields (`ENV` is their flags and help)."""

    prefix: str = Field(DEFAULT_PREFIX, min_length=1)
    zenoh_mode: Literal["client", "peer", "router"] = "client"
    zenoh_connect: CommaList = ()
    zenoh_listen: CommaList = ()
    zenoh_multicast: bool = False
    zenoh_config: str | None = None
    connect_timeout_s: float | None = Field(None, ge=0)  # None: the caller's default
    workers: int = Field(2, ge=1)
    queue_size: int = Field(16, ge=0)
    max_payload: Annotated[dict[str, int], NoDecode, BeforeValidator(_payload_limits)] = {}
    shutdown_grace_s: float = Field(10.0, ge=0)
    debug_ping_delay_s: float = Field(0.0, ge=0, allow_inf_nan=False)
    log_level: Annotated[
        Literal["DEBUG", "INFO", "WARNING", "ERROR"],
        BeforeValidator(lambda value: value.upper() if isinstance(value, str) else value),
    ] = "INFO"


def runtime_settings(
    args: argparse.Namespace | None = None,
    env: Mapping[str, str] | None = None,
    *,
    connect_timeout_s: float = 10.0,
) -> RuntimeSettings:
    """Settings from flags, then LENSDFF_* environment variables, then defaults.

    Raises `SettingsError` (a ValueError) naming the variable and the values it takes."""
    try:
        read = load_settings(RuntimeEnv, env, args)
    except SettingsError as error:
        raise SettingsError(f"bad configuration: {error}") from None
    zenoh_settings = ZenohSettings(
        mode=read.zenoh_mode,
        connect=list(read.zenoh_connect),
        listen=list(read.zenoh_listen),
        multicast=read.zenoh_multicast,
        config_file=read.zenoh_config,
        connect_timeout_s=(
            connect_timeout_s if read.connect_timeout_s is None else read.connect_timeout_s
        ),
        # An operator's larger payload limit raises the cap with it (the router's config
        # must be raised to match: docs/deployment.md).
        max_message_size=max_message_size(read.max_payload),
    )
    return RuntimeSettings(
        prefix=read.prefix,
        zenoh=zenoh_settings,
        workers=read.workers,
        queue_size=read.queue_size,
        max_payload=dict(read.max_payload),
        shutdown_grace_s=read.shutdown_grace_s,
        log_level=read.log_level,
        debug_ping_delay_s=read.debug_ping_delay_s,
    )
