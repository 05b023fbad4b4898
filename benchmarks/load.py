"""Load on the live stack: concurrent robots asking the planner for grasps.

Starts a local stack (router + four services as processes, temp dir, unique prefix),
records a demo per primitive used (or reuses a demo store given by --data-dir), renders
the test scenes with the evaluator, then runs --clients threads, each with its own Zenoh
session and `Client` (which shares requests out among a service's instances), each
sending --requests `planner/grasp` requests (prompts, primitives and scenes mixed) with a
timeout. Every request is classified from the replies Zenoh delivered for it, on every
attempt the client made (`RequestTrace`):

* answered: exactly one ok reply, a GraspReply with grasps;
* busy: a typed `busy`/`unavailable` error (every instance refused, or none answered);
* error: any other typed error (printed with its message);
* lost: no reply at all before the request's timeout;
* duplicated: more than one ok reply for one request. Each attempt's get uses
  consolidation NONE, so Zenoh delivers every reply any queryable sends for it, and its
  reply channel closes only when every replier has finished the query or the timeout
  passed: after the run, counting the ok replies on every attempt's channel counts
  exactly how often the request was answered.

`--instances 2` runs two planner and two evaluator instances (one trial worker each,
LENSDFF_EVAL_WORKERS=1) and then measures the evaluator alone: --eval-clients threads
send --eval-requests `evaluate` requests each (the warm-up's grasps on their scenes) with
both instances up, then again after the second instance is stopped, and reports the trials
per second of each and their ratio. Those requests are classified as above and counted in
`requests`..`duplicated` too; the latency percentiles are the grasp requests'.

Peak RSS of each process is sampled with psutil every --sample-s in a thread; memory
before (after the warm-up requests) and after the run (after --settle-s) gives the growth.
`--router-shared-memory on` starts the router with Zenoh shared memory as before the fix
of issue 9 (each new client session's 16 MiB SHM pool then stays mapped in the router and
the planner: see `lensdff.app.router`), to compare. The last line is machine-readable:
`requests=… answered=… busy=… lost=… duplicated=… p50_ms=… p95_ms=… p99_ms=… mem_growth_pct=…`,
with `--instances 2` followed by `instances=2 planner_split=…/… eval_trials=… `
`eval_trials_per_s_2=… eval_trials_per_s_1=… eval_speedup=…`.

    .venv/bin/python benchmarks/load.py                    # 8 clients x 25 requests
    .venv/bin/python benchmarks/load.py --clients 2 --requests 3
    .venv/bin/python benchmarks/load.py --instances 2 --clients 4 --requests 5
"""

from __future__ import annotations

import argparse
import random
import shutil
import signal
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
from lensdff.app.main_job import usable_demos
from lensdff.app.record import NoHoldingGraspError, record_demo, scene_of
from lensdff.app.router import SHARED_MEMORY_ENV
from lensdff.app.stack import LocalStack, free_port
from lensdff.shared.client import Client, RequestTrace
from lensdff.shared.codec import encode
from lensdff.shared.errors import LensdffError, RequestTimeoutError, UnavailableError
from lensdff.shared.messages import (
    EvaluateReply,
    EvaluateRequest,
    GraspReply,
    GraspRequest,
    Observation,
    ObserveReply,
    ObserveRequest,
    Scene,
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
    verb: str = "grasp"
    trace: RequestTrace | None = None
    trials: int = 0  # evaluate: the trials it ran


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
    client: Client,
    service: str,
    verb: str,
    payload: bytes,
    encoding: str,
    timeout_s: float,
) -> Outcome:
    """One request through the client, classified (see the module); `duplicated` is
    found by `settle`."""
    trace = RequestTrace()
    started = time.monotonic()
    try:
        reply = client.request_bytes(
            service, verb, payload, encoding=encoding, timeout_s=timeout_s, trace=trace
        )
    except RequestTimeoutError as error:
        if trace.ok_read == 0 and trace.err_read == 0:
            return Outcome(
                "lost", detail=f"no reply within {timeout_s:g} s", verb=verb, trace=trace
            )
        return Outcome("error", None, f"{error.code}: {error.message[:160]}", verb, trace)
    except UnavailableError as error:  # busy too
        return Outcome("busy", None, f"{error.code}: {error.message[:160]}", verb, trace)
    except LensdffError as error:
        return Outcome("error", None, f"{error.code}: {error.message[:160]}", verb, trace)
    latency = time.monotonic() - started
    if isinstance(reply, GraspReply) and not reply.grasps:
        return Outcome("error", latency, "a GraspReply without grasps", verb, trace)
    trials = len(reply.results) if isinstance(reply, EvaluateReply) else 0
    return Outcome("answered", latency, verb=verb, trace=trace, trials=trials)


def settle(outcomes: list[Outcome]) -> None:
    """Mark every request answered more than once `duplicated` (waits until each of its
    attempts' queries has ended)."""
    for outcome in outcomes:
        if outcome.trace is not None and outcome.trace.ok_replies() > 1:
            outcome.kind = "duplicated"
            outcome.detail = f"{outcome.trace.ok_read} ok replies"


def evaluator_load(
    stack: LocalStack, jobs: list[list[tuple[bytes, str]]], timeout_s: float
) -> tuple[list[Outcome], float]:
    """Each job list sent by a thread with its own client; (outcomes, wall seconds)."""
    outcomes: list[Outcome] = []
    lock = threading.Lock()

    def sender(client_jobs: list[tuple[bytes, str]]) -> None:
        with stack.connect() as own:
            mine = [
                one_request(own, "evaluator", "evaluate", payload, encoding, timeout_s)
                for payload, encoding in client_jobs
            ]
            settle(mine)  # while the session is open: every late reply is counted
        with lock:
            outcomes.extend(mine)

    threads = [threading.Thread(target=sender, args=(j,)) for j in jobs]
    started = time.monotonic()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return outcomes, time.monotonic() - started


def wait_instances(stack: LocalStack, service: str, count: int, timeout_s: float = 30.0) -> None:
    """Until a new client sees exactly `count` live instances of `service`."""
    deadline = time.monotonic() + timeout_s
    with stack.connect() as client:
        while len(client.instances(service)) != count:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{service} does not have {count} instances")
            time.sleep(0.1)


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
        "--instances",
        type=int,
        choices=(1, 2),
        default=1,
        help="planner and evaluator instances (2: also the evaluator's 2-against-1 run)",
    )
    parser.add_argument("--eval-clients", type=int, default=4, help="evaluate senders")
    parser.add_argument(
        "--eval-requests", type=int, default=3, help="evaluate requests per sender and run"
    )
    parser.add_argument(
        "--router-shared-memory",
        choices=("on", "off"),
        default="off",
        help="the router's Zenoh shared memory (on: as before issue 9's fix, to compare)",
    )
    args = parser.parse_args(argv)
    config = LoadConfig()
    shared = args.instances > 1

    run_dir = Path(tempfile.mkdtemp(prefix="lensdff-load-"))
    data_dir = args.data_dir or run_dir / "data"
    stack = LocalStack(
        run_dir=run_dir,
        port=free_port(),
        prefix=f"load-{uuid.uuid4().hex[:8]}",
        env={
            "LENSDFF_DATA_DIR": str(data_dir),
            SHARED_MEMORY_ENV: args.router_shared_memory,
            # One trial worker per evaluator instance: each instance is one core's work.
            **({"LENSDFF_EVAL_WORKERS": "1"} if shared else {}),
        },
        instances={"planner": args.instances, "evaluator": args.instances} if shared else {},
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
            # Warm-up: one grasp per target (each planner instance), so 'before' is a
            # serving steady state; its grasps are what the evaluator run evaluates.
            evaluations: list[EvaluateRequest] = []
            scenes: dict[str, Scene] = {
                t.target: scene_of(client, t.scene_seed, list(t.objects)) for t in targets
            }
            for target in targets:
                request = GraspRequest(
                    prompt=target.prompts[0],
                    primitive=target.primitive,
                    observations=views[target.target],
                    num_grasps=config.num_grasps,
                )
                for _ in range(args.instances):
                    t0 = time.monotonic()
                    try:
                        warm = client.request("planner", "grasp", request, timeout_s=args.timeout_s)
                    except LensdffError as error:
                        print(f"warm-up {target.target}: {error}", flush=True)
                        continue
                    assert isinstance(warm, GraspReply)
                    print(
                        f"warm-up {target.target}: {len(warm.grasps)} grasps in "
                        f"{time.monotonic() - t0:.2f} s",
                        flush=True,
                    )
                    evaluations.append(
                        EvaluateRequest(
                            scene=scenes[target.target], target=target.target, grasps=warm.grasps
                        )
                    )

        pids = {name: p.pid for name, p in stack.processes.items()}
        sampler = MemorySampler(pids, args.sample_s)
        before = sampler.rss()
        sampler.start()
        outcomes: list[Outcome] = []
        lock = threading.Lock()

        def robot(client_jobs: list[tuple[bytes, str]]) -> None:
            with stack.connect() as own:  # each client its own Zenoh session
                mine = [
                    one_request(own, "planner", "grasp", payload, encoding, args.timeout_s)
                    for payload, encoding in client_jobs
                ]
                settle(mine)  # while the session is open: every late reply is counted
            with lock:
                outcomes.extend(mine)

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
        eval_rates: dict[int, float] = {}
        eval_trials = 0
        if shared and evaluations:
            # The evaluator alone: with both instances, then with the second one stopped.
            rng = random.Random(args.seed + 1)
            eval_jobs = [
                [encode(rng.choice(evaluations)) for _ in range(args.eval_requests)]
                for _ in range(args.eval_clients)
            ]
            for count in (2, 1):
                if count == 1:
                    stack.kill("evaluator-2", signal.SIGTERM)
                    wait_instances(stack, "evaluator", 1)
                done, wall = evaluator_load(stack, eval_jobs, args.timeout_s)
                outcomes.extend(done)
                trials = sum(o.trials for o in done if o.kind == "answered")
                eval_trials = max(eval_trials, trials)
                eval_rates[count] = trials / wall
                split = Counter(
                    o.trace.instance_id for o in done if o.trace and o.kind == "answered"
                )
                print(
                    f"evaluator x{count}: {trials} trials in {wall:.1f} s = "
                    f"{eval_rates[count]:.2f} trials/s (answered per instance: "
                    f"{', '.join(f'{i}: {n}' for i, n in sorted(split.items(), key=str))})",
                    flush=True,
                )
    finally:
        stack.down()

    counts = Counter(o.kind for o in outcomes)
    latencies = [
        o.latency_s for o in outcomes if o.kind == "answered" and o.latency_s and o.verb == "grasp"
    ]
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
    grasps_answered = sum(1 for o in outcomes if o.kind == "answered" and o.verb == "grasp")
    shared_fields = ""
    if shared:
        split = Counter(
            o.trace.instance_id
            for o in outcomes
            if o.trace and o.verb == "grasp" and o.kind == "answered"
        )
        print(f"planner answers per instance: {dict(split)}")
        rate_2, rate_1 = eval_rates.get(2, float("nan")), eval_rates.get(1, float("nan"))
        shared_fields = (
            f" instances={args.instances} planner_split="
            f"{'/'.join(str(n) for _i, n in sorted(split.items(), key=str))} "
            f"eval_trials={eval_trials} eval_trials_per_s_2={rate_2:.3f} "
            f"eval_trials_per_s_1={rate_1:.3f} "
            f"eval_speedup={rate_2 / rate_1 if rate_1 > 0 else float('nan'):.2f}"
        )
    print(
        f"wall {wall_s:.1f} s, throughput {grasps_answered / wall_s:.2f} grasps/s, "
        f"errors {counts['error']}, services' RSS {total_before / mib:.0f} -> "
        f"{total_after / mib:.0f} MiB after {args.settle_s:g} s settle"
    )
    print(
        f"requests={requests} answered={counts['answered']} busy={counts['busy']} "
        f"lost={counts['lost']} duplicated={counts['duplicated']} "
        f"p50_ms={percentile_ms(latencies, 50):.0f} p95_ms={percentile_ms(latencies, 95):.0f} "
        f"p99_ms={percentile_ms(latencies, 99):.0f} mem_growth_pct={growth:.1f}" + shared_fields
    )
    if not args.keep and args.data_dir is None:
        shutil.rmtree(run_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
