"""The `lensdff` command line."""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from lensdff.app.stack import LocalStack, default_run_dir, stack_env
from lensdff.app.tools import OFFLINE_TOOLS, run_offline_tool
from lensdff.shared import __version__
from lensdff.shared.client import Client
from lensdff.shared.config import (
    DEFAULT_ROUTER_PORT,
    add_runtime_arguments,
    parse_size,
    runtime_settings,
)
from lensdff.shared.errors import LensdffError
from lensdff.shared.health import add_health_arguments, health
from lensdff.shared.keys import SERVICES
from lensdff.shared.messages import PingReply, PingRequest, message_types, part_types
from lensdff.shared.runtime import configure_logging


def _runtime_parent() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    add_runtime_arguments(parent)
    return parent


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lensdff", description="LensDFF few-shot dexterous grasping services"
    )
    parser.add_argument("--version", action="version", version=f"lensdff {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    runtime = _runtime_parent()

    stack = commands.add_parser("stack", help="the local stack: router + four services")
    stack_commands = stack.add_subparsers(dest="stack_command", required=True)
    up = stack_commands.add_parser("up", help="start router and services as processes")
    up.add_argument("--port", type=int, default=DEFAULT_ROUTER_PORT, help="router TCP port")
    up.add_argument("--prefix", default=None, help="key prefix (default lensdff)")
    up.add_argument("--services", default=",".join(SERVICES), help="comma-separated subset")
    up.add_argument("--timeout-s", type=float, default=180.0, help="wait this long for health")
    for name in ("down", "status"):
        stack_commands.add_parser(name, help=f"{name} the local stack")
    for sub in stack_commands.choices.values():
        sub.add_argument("--run-dir", type=Path, default=None, help="default ~/.lensdff/stack")

    health_parser = commands.add_parser(
        "health",
        parents=[runtime],
        help="every instance of each service: health, queue depth, uptime, round trip",
    )
    add_health_arguments(health_parser)

    ping = commands.add_parser(
        "ping", parents=[runtime], help="round trips of a payload to one service"
    )
    ping.add_argument("service", choices=SERVICES)
    ping.add_argument("--size", default="1KB", help="payload size, e.g. 1KB, 1MB, 10MiB")
    ping.add_argument("--count", type=int, default=10)
    ping.add_argument("--timeout-s", type=float, default=10.0)

    schema = commands.add_parser("schema", help="JSON Schema of every message")
    schema.add_argument("names", nargs="*", help="only these messages/parts")

    commands.add_parser("router", help="run the embedded zenoh router (see lensdff-router)")

    from lensdff.app import commands as jobs
    from lensdff.app import main_job

    run = commands.add_parser(
        "run",
        parents=[runtime],
        help="the main job: stack, demos, grasps on the test scenes, evaluation, report",
    )
    main_job.add_arguments(run, main_job=True)
    bench = commands.add_parser(
        "benchmark", parents=[runtime], help="the simulation benchmark, every method"
    )
    main_job.add_arguments(bench, main_job=False)
    demo = commands.add_parser("demo", help="add, record, list, export demos")
    jobs.add_demo_arguments(demo, parents=[runtime])
    grasp = commands.add_parser(
        "grasp", parents=[runtime], help="grasp an object of a simulated scene via the planner"
    )
    jobs.add_grasp_arguments(grasp)
    from lensdff.app import tune

    tune_parser = commands.add_parser(
        "tune",
        parents=[runtime],
        help="tune tau, or measure each demo for retrieval, by grasp success on the demo objects",
    )
    tune.add_arguments(tune_parser)
    commands.add_parser("train-vision", help="train the embedded vision model (see --help)")
    commands.add_parser("render-grasp", help="picture of a hand grasping an object (PNG)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["router"]:
        from lensdff.app.router import main as router_main

        return router_main(argv[1:])
    if argv[:1] and argv[0] in OFFLINE_TOOLS:
        return run_offline_tool(OFFLINE_TOOLS[argv[0]], argv[1:])
    args = build_parser().parse_args(argv)
    configure_logging("WARNING", "lensdff")
    # SIGTERM (a `timeout`, a CI or job-runner kill) unwinds like Ctrl-C, so a local stack
    # that a command started is stopped by its `finally` rather than left running.
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        if args.command == "stack":
            return _stack(args)
        if args.command == "health":
            return health(args)
        if args.command == "ping":
            return _ping(args)
        if args.command == "schema":
            return _schema(args)
        if args.command in ("run", "benchmark"):
            from lensdff.app.main_job import run

            return run(args, main_job=args.command == "run")
        if args.command == "tune":
            from lensdff.app.tune import main as tune_main

            return tune_main(args)
        if args.command == "demo":
            from lensdff.app.commands import demo_main

            return demo_main(args)
        if args.command == "grasp":
            from lensdff.app.commands import grasp_main

            return grasp_main(args)
    except LensdffError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 2


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def _stack(args: argparse.Namespace) -> int:
    run_dir = args.run_dir or default_run_dir()
    existing = LocalStack.load(run_dir)
    if args.stack_command == "up":
        if existing is not None and any(p.alive() for p in existing.processes.values()):
            print(f"the stack in {run_dir} is already up (`lensdff stack down` stops it)")
            return _print_status(existing)
        stack = LocalStack(
            run_dir=run_dir,
            port=args.port,
            prefix=args.prefix or "lensdff",
            services=tuple(s.strip() for s in args.services.split(",") if s.strip()),
        )
        print(f"starting router on {stack.endpoint} and {', '.join(stack.services)} ...")
        started = time.monotonic()
        try:
            stack.up(timeout_s=args.timeout_s)
        except BaseException:  # a failed start, Ctrl-C or SIGTERM: leave nothing running
            stack.down()
            raise
        print(f"stack up in {time.monotonic() - started:.1f} s; logs in {run_dir}")
        if stack.endpoint != f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}" or stack.prefix != "lensdff":
            exports = " ".join(f"{k}={v}" for k, v in stack_env(stack).items())
            print(f"other shells reach it with: export {exports}")
        return 0
    if existing is None:
        print(f"no stack in {run_dir}")
        return 0 if args.stack_command == "down" else 1
    if args.stack_command == "down":
        stopped = existing.down()
        print(f"stopped {', '.join(stopped) if stopped else 'nothing (all had exited)'}")
        return 0
    return _print_status(existing)


def _print_status(stack: LocalStack) -> int:
    all_alive = True
    for name, process in stack.processes.items():
        alive = process.alive()
        all_alive &= alive
        print(
            f"{name:<11} pid {process.pid:<8} {'running' if alive else 'EXITED':<8} "
            f"{process.log_path}"
        )
    return 0 if all_alive and stack.processes else 1


def _ping(args: argparse.Namespace) -> int:
    size = parse_size(args.size)
    settings = runtime_settings(args, connect_timeout_s=5.0)
    request = PingRequest(payload=np.random.default_rng(0).integers(0, 256, size, np.uint8))
    times_ms = []
    with Client.connect(settings) as client:
        for _ in range(max(1, args.count)):
            started = time.perf_counter()
            reply = client.request(args.service, "ping", request, timeout_s=args.timeout_s)
            times_ms.append((time.perf_counter() - started) * 1000)
            assert isinstance(reply, PingReply)
            if not np.array_equal(reply.payload, request.payload):
                print("error: the echoed payload differs from what was sent", file=sys.stderr)
                return 1
    median_ms = statistics.median(times_ms)
    throughput = 2 * size / (median_ms / 1000) / 1e6 if size else 0.0
    print(
        f"{args.service}: {len(times_ms)} round trips of {size} bytes: median {median_ms:.2f} ms, "
        f"min {min(times_ms):.2f} ms, max {max(times_ms):.2f} ms, {throughput:.1f} MB/s both ways"
    )
    print(f"rtt_median_ms={median_ms:.3f} size_bytes={size} count={len(times_ms)}")
    return 0


def _schema(args: argparse.Namespace) -> int:
    catalogue = {**part_types(), **message_types()}
    names = args.names or sorted(catalogue)
    unknown = [name for name in names if name not in catalogue]
    if unknown:
        raise ValueError(
            f"unknown message {', '.join(unknown)}; known: {', '.join(sorted(catalogue))}"
        )
    schemas = {name: catalogue[name].model_json_schema() for name in names}
    print(json.dumps(schemas, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
