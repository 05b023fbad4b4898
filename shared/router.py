"""The embedded Zenoh router: zenoh-python in router mode (the local stack's default).

In a deployment the `eclipse/zenoh` image's `zenohd` takes this place (it also serves
the REST plugin); services and clients cannot tell the two apart.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Sequence

from lensdff.shared.config import DEFAULT_ROUTER_ENDPOINT, ZenohSettings
from lensdff.shared.runtime import configure_logging
from lensdff.shared.session import open_session

log = logging.getLogger(__name__)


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
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    configure_logging(args.log_level.upper(), "router")

    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    settings = ZenohSettings(
        mode="router",
        listen=[e.strip() for e in args.listen.split(",") if e.strip()],
        connect=[e.strip() for e in args.connect.split(",") if e.strip()],
        config_file=args.zenoh_config,
        connect_timeout_s=30.0,
    )
    session = open_session(settings, stop=stop)
    log.info("zenoh router %s listening on %s", session.zid(), ", ".join(settings.listen))
    stop.wait()
    session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
