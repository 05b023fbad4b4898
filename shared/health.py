"""`lensdff-health`: ask every instance of each service for its health and print the replies.

What the images' health checks run (it needs nothing beyond the shared layer), and what
`lensdff health` prints: one line per instance (id, status, round trip, uptime, queue
depth, version, backends), from one `health` query to all of a service's instances
(`Client.health_all`), beside the instances their liveliness tokens say are alive: one
with a token that did not answer is listed `SILENT`. Exit status 1 when a service has no
instance that answers.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from lensdff.shared.client import Client
from lensdff.shared.config import add_runtime_arguments, runtime_settings
from lensdff.shared.errors import LensdffError
from lensdff.shared.keys import SERVICES
from lensdff.shared.messages import Health


def add_health_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("services", nargs="*", default=list(SERVICES))
    parser.add_argument("--timeout-s", type=float, default=3.0)
    parser.add_argument("--json", action="store_true", help="print the replies as JSON")


def service_health(client: Client, service: str, timeout_s: float) -> dict[str, Any]:
    """Every instance of `service`: `instances` (health fields and `rtt_ms`, by id) and
    `silent` (ids whose liveliness token is up but that did not answer)."""
    answered = client.health_all(service, timeout_s=timeout_s)
    ids = {health.instance_id for health, _rtt in answered}
    alive = {stats.instance_id for stats in client.instances(service)}
    return {
        "instances": [
            {**health.model_dump(mode="json"), "rtt_ms": rtt_s * 1000} for health, rtt_s in answered
        ],
        "silent": sorted(alive - ids),
    }


def _line(service: str, reply: Health, rtt_ms: float) -> str:
    backends = ", ".join(f"{k}={v}" for k, v in reply.backends.items()) or "-"
    queue = f"{reply.queue_depth}/{reply.queue_capacity}"
    return (
        f"{service:<11} {reply.instance_id:<12} {reply.status:<8} {rtt_ms:>7.2f} "
        f"{reply.uptime_s:>9.1f} {queue:>7}  {reply.version:<8} {backends}"
    )


def health(args: argparse.Namespace) -> int:
    """Print each service's instances: health and round-trip time; 1 if a service has none
    that answers."""
    settings = runtime_settings(args, connect_timeout_s=5.0)
    replies: dict[str, dict[str, Any]] = {}
    missing = 0
    with Client.connect(settings) as client:
        if not args.json:
            print(
                f"{'service':<11} {'instance':<12} {'status':<8} {'rtt ms':>7} "
                f"{'uptime s':>9} {'queue':>7}  version  backends"
            )
        for service in args.services:
            try:
                listing = service_health(client, service, args.timeout_s)
            except KeyError as error:  # not a service: name the ones there are
                raise ValueError(error.args[0]) from None
            replies[service] = listing
            if not listing["instances"]:
                missing += 1
            if args.json:
                continue
            if not listing["instances"] and not listing["silent"]:
                print(f"{service:<11} {'-':<12} {'MISSING':<8}  no instance answered")
            for item in listing["instances"]:
                reply = Health.model_validate({k: v for k, v in item.items() if k != "rtt_ms"})
                print(_line(service, reply, item["rtt_ms"]))
            for instance_id in listing["silent"]:
                print(
                    f"{service:<11} {instance_id:<12} {'SILENT':<8}  alive (liveliness token) "
                    f"but no health reply within {args.timeout_s:g} s"
                )
    if args.json:
        print(json.dumps(replies, indent=2))
    return 1 if missing else 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lensdff-health",
        description="the health and round-trip time of every instance of each LensDFF service",
    )
    add_runtime_arguments(parser)
    add_health_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return health(args)
    except ValueError as error:  # a bad setting or service name: say which
        parser.error(str(error))
    except LensdffError as error:  # no router to reach
        print(error, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
