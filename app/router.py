"""The embedded Zenoh router: zenoh-python in router mode (the local stack's default).

In a deployment the `eclipse/zenoh` image's `zenohd` takes this place (it also serves
the REST plugin); services and clients cannot tell the two apart.

Shared memory is off in the router by default (`--shared-memory on` to allow it). With it
on, every client session that sends a payload over Zenoh's threshold (3 KiB; a grasp
request with two views is megabytes) allocates its own 16 MiB SHM pool, and each process
that receives from it, the router and the planner, maps that pool locked and keeps it
after the session closes (eclipse-zenoh/zenoh#2787): under the load benchmark, which
opens new client sessions every round, router and planner grew by 16 MiB per client
session. A transport is SHM only when both ends enable it, so with the router's off no
link of the stack uses SHM, whatever the clients' and services' configs say; payloads
go over the (loopback) TCP link instead. The setting is applied after `--zenoh-config`;
`LENSDFF_ROUTER_SHARED_MEMORY=on` (or the flag) turns it back on.

Like every session of the stack, the router caps one message at the largest per-verb
payload limit plus headroom (`max_message_size` in `lensdff.shared.config`, inherited from
`ZenohSettings`), where Zenoh's default is 1 GiB. With `--zenoh-config
docker/zenoh/router-tls.json5` (certificate paths made local) it is the TLS profile's
router, access control included (docs/deployment.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh
from lensdff.shared.config import DEFAULT_ROUTER_ENDPOINT, ZenohSettings
from lensdff.shared.runtime import configure_logging
from lensdff.shared.session import open_session

log = logging.getLogger(__name__)

# The router's shared-memory switch: --shared-memory, else this variable, else off.
SHARED_MEMORY_ENV = "LENSDFF_ROUTER_SHARED_MEMORY"
SHARED_MEMORY_CHOICES = ("on", "off")


@dataclass
class RouterSettings(ZenohSettings):
    """`ZenohSettings` plus the router's shared-memory switch (see the module docstring)."""

    shared_memory: bool = False

    def to_zenoh_config(self) -> zenoh.Config:
        config = super().to_zenoh_config()
        config.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        return config


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lensdff-router", description=__doc__)
    parser.add_argument(
        "--listen",
        default=DEFAULT_ROUTER_ENDPOINT,
        help=f"comma-separated endpoints to listen on (default {DEFAULT_ROUTER_ENDPOINT})",
    )
    parser.add_argument(
        "--connect", default="", help="comma-separated routers to link to (multi-host setups)"
    )
    parser.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config applied first")
    parser.add_argument(
        "--shared-memory",
        choices=SHARED_MEMORY_CHOICES,
        default=os.environ.get(SHARED_MEMORY_ENV, "off"),
        help=f"Zenoh shared-memory transport (default ${SHARED_MEMORY_ENV}, else off: SHM "
        "pools of closed client sessions stay mapped in the router and the services)",
    )
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    if args.shared_memory not in SHARED_MEMORY_CHOICES:
        parser.error(f"{SHARED_MEMORY_ENV} must be on or off, not {args.shared_memory!r}")
    configure_logging(args.log_level.upper(), "router")

    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    settings = RouterSettings(
        mode="router",
        listen=[e.strip() for e in args.listen.split(",") if e.strip()],
        connect=[e.strip() for e in args.connect.split(",") if e.strip()],
        config_file=args.zenoh_config,
        connect_timeout_s=30.0,
        shared_memory=args.shared_memory == "on",
    )
    session = open_session(settings, stop=stop)
    log.info(
        "zenoh router %s listening on %s (shared memory %s)",
        session.zid(),
        ", ".join(settings.listen),
        args.shared_memory,
    )
    stop.wait()
    session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
