"""The benchmarks that need a stack start their own and stop it: each run here with a
tiny size on a machine where no stack of theirs is up."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import psutil
import pytest

pytestmark = pytest.mark.slow

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


# Every process the benchmark starts inherits this variable: what is left with it is its.
MARK = "BENCHMARK_STACK_TEST_MARK"


def _run(script: str, *args: str, timeout_s: float = 600.0) -> str:
    mark = uuid.uuid4().hex
    done = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env={**os.environ, MARK: mark},
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    # What it started, it stopped: no router or service process of its run is left.
    left = [p.info["cmdline"] for p in psutil.process_iter(["cmdline"]) if _marked(p, mark)]
    assert not left, left
    return done.stdout.strip().splitlines()[-1]


def _marked(process: psutil.Process, mark: str) -> bool:
    try:
        return process.environ().get(MARK) == mark
    except psutil.Error:
        return False


def _figures(line: str) -> dict[str, str]:
    return dict(item.split("=", 1) for item in line.split())


def test_the_grasp_benchmark_starts_its_stack_and_compares_the_planners(tmp_path) -> None:  # type: ignore[no-untyped-def]
    line = _run(
        "grasp.py",
        "--layouts", "1", "--targets", "soup can", "--grasps", "1", "--pairs", "1",
        "--home", str(tmp_path / "home"),
    )  # fmt: skip
    figures = _figures(line)
    assert figures["grasps"] == "1"
    for name in ("grasp_s_median_before", "grasp_s_median", "held3s_before", "held3s"):
        assert float(figures[name]) >= 0.0
    assert float(figures["concurrent_over_sequential"]) > 0.0


def test_the_transport_benchmark_starts_its_stack() -> None:
    figures = _figures(_run("transport.py", "--repeats", "4", timeout_s=300.0))
    assert figures, "no name=value figures on the last line"


def test_the_fuzz_benchmark_starts_its_stack() -> None:
    figures = _figures(
        _run("fuzz.py", "--cases", "24", "--seed", "0", "--new-stack", timeout_s=300.0)
    )
    assert figures["crashes"] == "0" and figures["hangs"] == "0"
