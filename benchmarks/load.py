"""Load on the live stack: concurrent robots asking the planner for grasps.

Starts a local stack (router + four services as processes, temp dir, unique prefix),
records a demo per primitive used (or reuses a demo store given by --data-dir), renders
the test scenes with the evaluator, then runs --clients threads, each with its own Zenoh
session, each sending --requests `planner/grasp` requests (prompts, primitives and scenes
mixed) with a timeout. Every request is classified from its raw Zenoh replies:

* answered: one ok reply, a GraspReply with grasps, whose echoed request id is ours;
* busy: one typed `busy`/`unavailable` error reply;
* error: any other typed error (printed with its message);
* lost: no reply before the get ended at its timeout;
* duplicated: more than one reply for one request. The get uses consolidation NONE, so
  Zenoh delivers every reply any queryable sends for this query, and the get's reply
  channel closes only when every replier has finished the query or the timeout passed:
  counting the replies on it counts exactly how often the request was answered.

Peak RSS of each process is sampled with psutil every --sample-s in a thread; memory
before (after the warm-up requests) and after the run (after --settle-s) gives the growth.
`--router-shared-memory on` starts the router with Zenoh shared memory as before the fix
of issue 9 (each new client session's 16 MiB SHM pool then stays mapped in the router and
the planner: see `lensdff.app.router`), to compare. The last line is machine-readable:
`requests=… answered=… busy=… lost=… duplicated=… p50_ms=… p95_ms=… p99_ms=… mem_growth_pct=…`

    .venv/bin/python benchmarks/load.py                    # 8 clients x 25 requests
    .venv/bin/python benchmarks/load.py --clients 2 --requests 3
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil
import zenoh
from lensdff.app.main_job import usable_demos
from lensdff.app.record import NoHoldingGraspError, record_demo, scene_of
from lensdff.app.router import SHARED_MEMORY_ENV
from lensdff.app.stack import LocalStack, free_port
from lensdff.shared.client import Client, RequestMeta
from lensdff.shared.codec import decode, encode
from lensdff.shared.messages import (
    ErrorReply,
    GraspReply,
    GraspRequest,
    Observation,
    ObserveReply,
    ObserveRequest,
)


@dataclass(frozen=True)
class DemoSpec:
    object_name: str
    primitive: str
    prompt: str
    scene_seed: int


@dataclass(frozen=True)
class TargetSpec:
    scene_seed: int
    objects: tuple[str, ...]
    target: str
    primitive: str
    prompts: tuple[str, ...]


@dataclass(frozen=True)
class LoadConfig:
    demos: tuple[DemoSpec, ...] = (
        DemoSpec("water bottle", "cylindrical", "a water bottle", 1000),
        DemoSpec("plum", "tripod", "a plum", 1001),
    )
    targets: tuple[TargetSpec, ...] = (
        TargetSpec(
            2000,
            ("soup can", "sugar box", "plum"),
            "soup can",
            "cylindrical",
            ("the soup can", "a soup can"),
        ),
        TargetSpec(
            2001,
            ("mustard bottle", "plum", "jello box"),
            "plum",
            "tripod",
            ("the plum", "a purple plum"),
        ),
        TargetSpec(
            2002,
            ("water bottle", "bowl", "banana"),
            "water bottle",
            "cylindrical",
            ("the water bottle", "a plastic bottle"),
        ),
    )
    num_grasps: int = 4
    views_per_request: int = 2  # the first test views of the target


@dataclass
class Outcome:
    kind: str  # answered | busy | error | lost | duplicated
    latency_s: float | None = None
    detail: str = ""


@dataclass
class MemorySampler:
    """Peak RSS (bytes) per process name, sampled in a thread."""

    pids: dict[str, int]
    period_s: float
    peak: dict[str, int] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)

    def rss(self) -> dict[str, int]:
        out = {}
        for name, pid in self.pids.items():
            try:
                out[name] = psutil.Process(pid).memory_info().rss
            except psutil.NoSuchProcess:
                out[name] = 0
        return out

    def run(self) -> None:
        while not self._stop.wait(self.period_s):
            for name, value in self.rss().items():
                self.peak[name] = max(self.peak.get(name, 0), value)

    def start(self) -> threading.Thread:
        thread = threading.Thread(target=self.run, daemon=True)
        thread.start()
        return thread

    def stop(self) -> None:
        self._stop.set()


def views_of(client: Client, target: TargetSpec, count: int) -> list[Observation]:
    scene = scene_of(client, target.scene_seed, list(target.objects))
    reply = client.request(
        "evaluator",
        "observe",
        ObserveRequest(scene=scene, view_set="test", target=target.target),
        timeout_s=120,
    )
    assert isinstance(reply, ObserveReply)
    return reply.observations[:count]


def one_request(
    session: zenoh.Session, key: str, payload: bytes, encoding: str, timeout_s: float
) -> Outcome:
    request_id = uuid.uuid4().hex
    started = time.monotonic()
    first: float | None = None
    replies = []
    for reply in session.get(
        key,
        payload=payload,
        encoding=encoding,
        timeout=timeout_s,
        target=zenoh.QueryTarget.BEST_MATCHING,
        consolidation=zenoh.ConsolidationMode.NONE,
        congestion_control=zenoh.CongestionControl.BLOCK,
        attachment=RequestMeta(timeout_s, request_id).encode(),
    ):
        first = first if first is not None else time.monotonic() - started
        replies.append(reply)
    if not replies:
        return Outcome("lost", detail=f"no reply within {timeout_s:g} s")
    if len(replies) > 1:
        return Outcome("duplicated", first, f"{len(replies)} replies")
    (reply,) = replies
    if reply.ok is not None:
        echoed = reply.ok.attachment
        echo = json.loads(echoed.to_bytes()) if echoed is not None else {}
        if echo.get("request_id") != request_id:
            return Outcome("error", first, f"reply echoes request id {echo!r}, not ours")
        grasp = decode(reply.ok.payload.to_bytes(), GraspReply)
        if not grasp.grasps:
            return Outcome("error", first, "a GraspReply without grasps")
        return Outcome("answered", first)
    text = reply.err.payload.to_bytes()
    try:
        error = ErrorReply.model_validate_json(text)
    except ValueError:
        if text.strip().lower() == b"timeout":
            return Outcome("lost", detail="zenoh timeout without a reply")
        return Outcome("error", first, f"untyped error reply {text[:100]!r}")
    kind = "busy" if error.code in ("busy", "unavailable") else "error"
    return Outcome(kind, first, f"{error.code}: {error.message[:160]}")


def percentile_ms(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1000.0, q)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=25, help="grasp requests per client")
    parser.add_argument("--timeout-s", type=float, default=120.0, help="each request's timeout")
    parser.add_argument("--data-dir", type=Path, help="reuse (and fill) this demo store")
    parser.add_argument("--settle-s", type=float, default=10.0, help="wait before 'after' RSS")
    parser.add_argument("--sample-s", type=float, default=0.2, help="RSS sampling period")
    parser.add_argument("--seed", type=int, default=0, help="request mix")
    parser.add_argument(
        "--rounds", type=int, default=1, help="repeat the whole load (RSS printed per round)"
    )
    parser.add_argument("--keep", action="store_true", help="leave the run folder in place")
    parser.add_argument(
        "--router-shared-memory",
        choices=("on", "off"),
        default="off",
        help="the router's Zenoh shared memory (on: as before issue 9's fix, to compare)",
    )
    args = parser.parse_args(argv)
    config = LoadConfig()

    run_dir = Path(tempfile.mkdtemp(prefix="lensdff-load-"))
    data_dir = args.data_dir or run_dir / "data"
    stack = LocalStack(
        run_dir=run_dir,
        port=free_port(),
        prefix=f"load-{uuid.uuid4().hex[:8]}",
        env={
            "LENSDFF_DATA_DIR": str(data_dir),
            SHARED_MEMORY_ENV: args.router_shared_memory,
        },
    )
    print(f"stack in {run_dir}, demo store {data_dir}", flush=True)
    t0 = time.monotonic()
    stack.up(timeout_s=300)
    print(f"stack up in {time.monotonic() - t0:.1f} s", flush=True)
    try:
        with stack.connect() as client:
            usable, _backend = usable_demos(client)
            have = {d.primitive for d in usable}
            for demo in config.demos:
                if demo.primitive in have:
                    continue
                t0 = time.monotonic()
                try:
                    scene = scene_of(client, demo.scene_seed, [demo.object_name])
                    summary = record_demo(
                        client, scene, demo.object_name, demo.primitive, demo.prompt
                    )
                    have.add(demo.primitive)
                    print(
                        f"recorded {summary.demo_id} ({demo.primitive}) in "
                        f"{time.monotonic() - t0:.1f} s",
                        flush=True,
                    )
                except NoHoldingGraspError as error:
                    print(f"no {demo.primitive} demo: {error.message}", flush=True)
            targets = [t for t in config.targets if t.primitive in have]
            if not targets:
                print("no demo for any target primitive", file=sys.stderr)
                return 1
            views = {t.target: views_of(client, t, config.views_per_request) for t in targets}
            rng = random.Random(args.seed)
            jobs: list[list[tuple[bytes, str]]] = []
            for _ in range(args.clients):
                client_jobs = []
                for _ in range(args.requests):
                    target = rng.choice(targets)
                    request = GraspRequest(
                        prompt=rng.choice(target.prompts),
                        primitive=target.primitive,
                        observations=views[target.target],
                        num_grasps=config.num_grasps,
                        seed=rng.randrange(1000),
                    )
                    client_jobs.append(encode(request))
                jobs.append(client_jobs)
            # Warm-up: one grasp per target, so 'before' is a serving steady state.
            key = client.keys.verb("planner", "grasp")
            for target in targets:
                payload, encoding = encode(
                    GraspRequest(
                        prompt=target.prompts[0],
                        primitive=target.primitive,
                        observations=views[target.target],
                        num_grasps=config.num_grasps,
                    )
                )
                warm = one_request(client.session, key, payload, encoding, args.timeout_s)
                print(
                    f"warm-up {target.target}: {warm.kind} {warm.latency_s or 0:.2f} s "
                    f"{warm.detail}",
                    flush=True,
                )

        pids = {name: p.pid for name, p in stack.processes.items()}
        sampler = MemorySampler(pids, args.sample_s)
        before = sampler.rss()
        sampler.start()
        outcomes: list[Outcome] = []
        lock = threading.Lock()

        def robot(client_jobs: list[tuple[bytes, str]]) -> None:
            with stack.connect() as own:  # each client its own Zenoh session
                for payload, encoding in client_jobs:
                    outcome = one_request(own.session, key, payload, encoding, args.timeout_s)
                    with lock:
                        outcomes.append(outcome)

        wall_s = 0.0
        per_round: list[dict[str, int]] = []
        for round_index in range(args.rounds):
            threads = [threading.Thread(target=robot, args=(j,)) for j in jobs]
            started = time.monotonic()
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            wall_s += time.monotonic() - started
            time.sleep(args.settle_s)
            per_round.append(sampler.rss())
            total = sum(v for k, v in per_round[-1].items() if k != "router")
            each = ", ".join(f"{k} {v / 2**20:.0f}" for k, v in per_round[-1].items())
            print(
                f"round {round_index + 1}: services' RSS {total / 2**20:.0f} MiB ({each} MiB)",
                flush=True,
            )
        after = per_round[-1]
        sampler.stop()
    finally:
        stack.down()

    counts = Counter(o.kind for o in outcomes)
    latencies = [o.latency_s for o in outcomes if o.kind == "answered" and o.latency_s]
    for detail, n in Counter(o.detail for o in outcomes if o.kind != "answered").most_common(8):
        print(f"  {n} x {detail}")
    services = [name for name in pids if name != "router"]
    mib = 1024 * 1024
    for name in pids:
        print(
            f"{name:<11} rss before {before[name] / mib:7.1f} MiB  peak "
            f"{sampler.peak.get(name, 0) / mib:7.1f} MiB  after {after[name] / mib:7.1f} MiB"
        )
    total_before = sum(before[s] for s in services)
    total_after = sum(after[s] for s in services)
    growth = 100.0 * (total_after - total_before) / total_before
    if len(per_round) > 1:
        first = sum(per_round[0][s] for s in services)
        print(
            f"growth after round 1: {100.0 * (first - total_before) / total_before:.1f} %, "
            f"from round 1 to round {len(per_round)}: "
            f"{100.0 * (total_after - first) / first:.1f} %"
        )
    requests = len(outcomes)
    print(
        f"wall {wall_s:.1f} s, throughput {counts['answered'] / wall_s:.2f} grasps/s, "
        f"errors {counts['error']}, services' RSS {total_before / mib:.0f} -> "
        f"{total_after / mib:.0f} MiB after {args.settle_s:g} s settle"
    )
    print(
        f"requests={requests} answered={counts['answered']} busy={counts['busy']} "
        f"lost={counts['lost']} duplicated={counts['duplicated']} "
        f"p50_ms={percentile_ms(latencies, 50):.0f} p95_ms={percentile_ms(latencies, 95):.0f} "
        f"p99_ms={percentile_ms(latencies, 99):.0f} mem_growth_pct={growth:.1f}"
    )
    if not args.keep and args.data_dir is None:
        shutil.rmtree(run_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
