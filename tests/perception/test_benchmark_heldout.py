"""`benchmarks/perception.py --heldout N`: the held-out categories reported beside the trained."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "perception.py"
FIGURES = ("select_acc_named", "select_acc_paraphrase", "absent_accept")
HELD_OUT = ("select_acc_heldout", "absent_accept_heldout")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_tiny_heldout_run_prints_the_trained_and_held_out_figures() -> None:
    done = subprocess.run(
        [sys.executable, str(BENCHMARK), "--scenes", "1", "--heldout", "2"],
        capture_output=True,
        text=True,
        timeout=800,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    last = done.stdout.strip().splitlines()[-1]
    figures = dict(item.split("=", 1) for item in last.split())
    assert list(figures) == [*FIGURES, *HELD_OUT, "heldout_prompts"]
    for name in (*FIGURES, *HELD_OUT):
        assert 0.0 <= float(figures[name]) <= 1.0, last
    assert int(figures["heldout_prompts"]) >= 2  # two named prompts per held-out object in view
    assert "held-out selection by category" in done.stdout
