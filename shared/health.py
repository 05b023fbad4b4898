"""`lensdff-health`: ask each service's `health` verb and print the replies.

What the images' health checks run (it needs nothing beyond the shared layer), and what
`lensdff health` prints. Exit status 1 when a service does not answer.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

from lensdff.shared.client import Client
from lensdff.shared.config import add_runtime_arguments, runtime_settings
from lensdff.shared.errors import LensdffError
from lensdff.shared.keys import SERVICES
from lensdff.shared.messages import Health


def add_health_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("services", nargs="*", default=list(SERVICES))
    parser.add_argument("--timeout-s", type=float, default=3.0)
    parser.add_argument("--json", action="store_true", help="print the replies as JSON")


def health(args: argparse.Namespace) -> int:
    """Print each service's health and round-trip time; 1 if any does not answer."""
    settings = runtime_settings(args, connect_timeout_s=5.0)
    replies: dict[str, dict[str, object]] = {}
    missing = 0
    with Client.connect(settings) as client:
        if not args.json:
            print(
                f"{'service':<11} {'status':<8} {'rtt ms':>7} {'uptime s':>9} "
                f"{'queue':>7}  version  backends"
            )
        for service in args.services:
            started = time.perf_counter()
            try:
                reply = client.request(service, "health", timeout_s=args.timeout_s)
            except LensdffError as error:
                missing += 1
                replies[service] = {"error": error.code, "message": error.message}
                if not args.json:
                    print(f"{service:<11} {'MISSING':<8} {'-':>7} {'-':>9} {'-':>7}  {error}")
                continue
            rtt_ms = (time.perf_counter() - started) * 1000
            assert isinstance(reply, Health)
            replies[service] = {**reply.model_dump(mode="json"), "rtt_ms": rtt_ms}
            if not args.json:
                backends = ", ".join(f"{k}={v}" for k, v in reply.backends.items()) or "-"
                queue = f"{reply.queue_depth}/{reply.queue_capacity}"
                print(
                    f"{service:<11} {reply.status:<8} {rtt_ms:>7.2f} {reply.uptime_s:>9.1f} "
                    f"{queue:>7}  {reply.version:<8} {backends}"
                )
    if args.json:
        print(json.dumps(replies, indent=2))
    return 1 if missing else 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lensdff-health", description="each LensDFF service's health and round-trip time"
    )
    add_runtime_arguments(parser)
    add_health_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return health(args)
    except ValueError as error:  # a bad setting: say which
        parser.error(str(error))
    except LensdffError as error:  # no router to reach
        print(error, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
