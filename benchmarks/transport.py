"""Round-trip time through the service runtime against a bare zenoh-python queryable.

Both paths go client -> router -> another process -> back, over loopback, in the same
run: the service path is `ping` on a real planner (codec, limits, worker pool, typed
client); the bare path is a queryable that echoes its payload. Requests alternate between
the two so drift affects both alike.

    python benchmarks/transport.py [--repeats 100]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh
from lensdff.app.stack import LocalStack, free_port
from lensdff.shared.config import ZenohSettings
from lensdff.shared.messages import PingReply, PingRequest
from lensdff.shared.session import open_session
from tqdm import tqdm

SIZES = {"1kb": 1_000, "1mb": 1_000_000, "10mb": 10_000_000}
BARE_KEY = "bench/bare/echo"


def serve_bare(endpoint: str) -> None:
    """The baseline: the least a zenoh-python echo service can do."""
    session = open_session(ZenohSettings(connect=[endpoint], connect_timeout_s=30))

    def echo(query: zenoh.Query) -> None:
        with query:
            query.reply(BARE_KEY, query.payload.to_bytes() if query.payload else b"")

    queryable = session.declare_queryable(BARE_KEY, echo, complete=True)
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    queryable.undeclare()
    session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--serve-bare", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve_bare:
        serve_bare(args.serve_bare)
        return

    with tempfile.TemporaryDirectory() as run_dir:
        stack = LocalStack(Path(run_dir), port=free_port(), prefix="bench", services=("planner",))
        stack.up()
        bare = subprocess.Popen(
            [sys.executable, __file__, "--serve-bare", stack.endpoint],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert bare.stdout is not None and bare.stdout.readline().strip() == "ready"
            results = measure(stack, args.repeats)
        finally:
            if bare.stdin:
                bare.stdin.close()
            bare.wait(10)
            stack.down()

    print(f"\n{'payload':>8} {'bare zenoh ms':>14} {'lensdff ms':>11} {'overhead':>9}")
    line = []
    for name in SIZES:
        bare_ms, service_ms = results[name]
        overhead = 100 * (service_ms - bare_ms) / bare_ms
        print(f"{name:>8} {bare_ms:>14.3f} {service_ms:>11.3f} {overhead:>8.1f}%")
        line.append(f"rtt_{name}_ms={service_ms:.3f}")
        line.append(f"bare_rtt_{name}_ms={bare_ms:.3f}")
    bare_1mb, service_1mb = results["1mb"]
    line.append(f"overhead_1mb_pct={100 * (service_1mb - bare_1mb) / bare_1mb:.1f}")
    print(" ".join(line))


def measure(stack: LocalStack, repeats: int) -> dict[str, tuple[float, float]]:
    results = {}
    with stack.connect() as client:
        for name, size in SIZES.items():
            payload = np.random.default_rng(size).integers(0, 256, size, np.uint8)
            raw = payload.tobytes()
            request = PingRequest(payload=payload)
            bare_ms: list[float] = []
            service_ms: list[float] = []
            for repeat in tqdm(range(repeats + 3), desc=f"{name} round trips", leave=False):
                started = time.perf_counter()
                replies = list(
                    client.session.get(
                        BARE_KEY,
                        payload=raw,
                        timeout=20,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                    )
                )
                elapsed_bare = time.perf_counter() - started
                # A real client must read what came back, so the baseline does too.
                assert replies[0].ok is not None and len(replies[0].ok.payload.to_bytes()) == size
                elapsed_bare = time.perf_counter() - started
                started = time.perf_counter()
                reply = client.request("planner", "ping", request, timeout_s=20)
                elapsed_service = time.perf_counter() - started
                assert isinstance(reply, PingReply) and len(reply.payload) == size
                if repeat >= 3:  # the first round trips warm up connections and buffers
                    bare_ms.append(elapsed_bare * 1000)
                    service_ms.append(elapsed_service * 1000)
            results[name] = (statistics.median(bare_ms), statistics.median(service_ms))
    return results


if __name__ == "__main__":
    main()
