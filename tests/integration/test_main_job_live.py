"""The main job as a user runs it: `lensdff run` in a fresh LENSDFF_HOME, end to end.

It starts its own stack (router + four services as processes), finds the demos it needs,
grasps the test scenes, draws the pictures, writes the report, stops the stack and prints
the summary line. Kept small, as far as the command line and the environment allow:

- `lensdff run` has no option for one scene or one target: every target of the 4 test
  scenes is grasped (12 per method, `--layouts` cannot go below one layout). What keeps
  it small is the demo store: it holds one demo, of the only primitive with a single test
  target (lumbrical: the sugar box of scene 2000), so lensdff plans and draws that one
  target and the other 11 end in a typed not_found after perception. The sampler, which
  needs no demo, still runs on all 12.
- That demo is made before the run through a short-lived stack of perception, distill and
  planner (views rendered here, one planner-sampled grasp, no trials), and the demo specs
  of the other primitives are marked as failed searches in `$LENSDFF_HOME/demo-failures.json`,
  the cache the main job reads, so that it records nothing (a search costs minutes).
- One grasp per target (`--grasps 1`), few optimiser iterations and initial grasps
  (`LENSDFF_PLANNER_ITERATIONS`, `LENSDFF_PLANNER_INITIAL_PER_GRASP`), one trial worker.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import make_stack
from lensdff.app import main_job
from lensdff.app.failures import FAILURES_FILE, failure_key
from lensdff.app.plan import TEST_SCENES, demo_specs, quick_first
from lensdff.app.record import RecordSettings, perceive_each
from lensdff.app.report import picture_name
from lensdff.app.stack import LocalStack
from lensdff.shared import messages as m
from lensdff.shared.config import ENV as RUNTIME_ENV
from lensdff.shared.sim.camera import demo_views, observe
from lensdff.shared.sim.scene import make_scene

pytestmark = pytest.mark.slow

PRIMITIVE = "lumbrical"  # the only primitive with one test target
METHODS = ("sampler", "lensdff")
SUCCESS_HEADER = (
    "| method | held > 3 s | held > 2 s | held > 1 s | held > 0 s | held > 3 s, clear "
    "| pre-grasp penetration | grasps |"
)
SUMMARY = re.compile(
    r"sampler_held3s=(?P<sampler>\S+) lensdff_held3s=(?P<lensdff>\S+) "
    r"lensdff_held0s=(?P<lensdff0>\S+) grasps=(?P<grasps>\d+)"
)
RUN_TIMEOUT_S = 600.0  # about a minute on 2 shared CPU cores


def _targets() -> list[tuple[int, str, str]]:
    return [(s.seed, t.object_name, t.primitive) for s in TEST_SCENES for t in s.targets]


(ONLY_TARGET,) = [(seed, name) for seed, name, primitive in _targets() if primitive == PRIMITIVE]


def _processes_of(home: Path) -> list[psutil.Process]:
    """Live processes started for `home`: the stack's (and their trial workers), found by
    the LENSDFF_HOME they inherited, so stacks of other tests or users never count."""
    found = []
    for process in psutil.process_iter(["pid"]):
        if process.pid == os.getpid():
            continue
        try:
            if process.environ().get("LENSDFF_HOME") == str(home):
                found.append(process)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


def _stop_what_is_left(home: Path) -> None:
    """Whatever the main job left of its stack (killed, timed out): `stack down`, then
    SIGKILL by pid what still carries this LENSDFF_HOME."""
    stack = LocalStack.load(home / "stack")
    if stack is not None and stack.processes:
        stack.down(timeout_s=10.0)
    for process in _processes_of(home):
        try:
            process.kill()
        except psutil.NoSuchProcess:
            pass


@pytest.fixture
def home(tmp_path: Path) -> Iterator[Path]:
    """A LENSDFF_HOME whose demo store holds one lumbrical demo and whose failure cache
    names every demo spec of the other primitives, so the main job records nothing."""
    home = tmp_path / "home"
    home.mkdir()
    scene_spec, spec = next(
        (scene, spec) for scene, spec in quick_first(demo_specs()) if spec.primitive == PRIMITIVE
    )
    seeding = make_stack(
        tmp_path / "seeding-stack",
        services=("perception", "distill", "planner"),
        env={"LENSDFF_DATA_DIR": str(home / "data"), "LENSDFF_HOME": str(home)},
    )
    try:
        seeding.up(timeout_s=180)
        scene = make_scene(scene_spec.seed, list(scene_spec.objects), len(scene_spec.objects))
        views = observe(scene, demo_views(scene, spec.object_name))
        with seeding.connect() as client:
            perceived = perceive_each(client, views, spec.prompt, timeout_s=120)
            clouds = [p.cloud for p in perceived]
            sampled = client.request(
                "planner",
                "sample",
                m.SampleRequest(
                    primitive=PRIMITIVE,
                    points_world=np.concatenate([c.points_world for c in clouds]),
                    normals_world=np.concatenate([c.normals_world for c in clouds]),
                    num_grasps=1,
                    seed=0,
                    table_z_m=scene.table_height_m,
                ),
                timeout_s=120,
            )
            assert isinstance(sampled, m.GraspReply) and len(sampled.grasps) == 1
            added = client.request(
                "distill",
                "demos/add",
                m.DemoAddRequest(
                    object_name=spec.object_name,
                    prompt=spec.prompt,
                    primitive=PRIMITIVE,
                    backend=perceived[0].backend,
                    language_feature=perceived[0].language_feature,
                    views=clouds,
                    grasp=sampled.grasps[0],
                ),
                timeout_s=120,
            )
            assert isinstance(added, m.DemoAddReply)
            usable, backend = main_job.usable_demos(client)
            assert [d.demo_id for d in usable] == [added.demo.demo_id]
    finally:
        seeding.down()
    # The key holds the record settings the main job searches with.
    timeout_s = inspect.signature(main_job.ensure_demos).parameters["timeout_s"].default
    settings = RecordSettings(timeout_s=timeout_s)
    failed = {
        failure_key(other, demo_scene.seed, str(backend), settings): "skipped by the test"
        for demo_scene, other in demo_specs()
        if other.primitive != PRIMITIVE
    }
    (home / FAILURES_FILE).write_text(json.dumps(failed, indent=1, sort_keys=True))
    yield home


def _lensdff() -> list[str]:
    """The console script a user types, next to this interpreter (else `python -m`)."""
    script = Path(sys.executable).with_name("lensdff")
    return [str(script)] if script.exists() else [sys.executable, "-m", "lensdff.app.cli"]


def _success_rows(results_md: str) -> dict[str, list[str]]:
    """results.md's success table (the one with the pre-grasp columns): method -> cells."""
    lines = results_md.splitlines()
    start = lines.index(SUCCESS_HEADER)
    assert lines[start + 1].startswith("|---"), lines[start + 1]
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        assert len(cells) == 8, line
        rows[cells[0]] = cells[1:]
    return rows


def _percent(cell: str) -> float:
    assert cell.endswith(" %") and "±" not in cell, cell  # one layout: no spread
    value = float(cell.removesuffix(" %"))
    assert 0.0 <= value <= 100.0, cell
    return value


@pytest.mark.timeout(RUN_TIMEOUT_S + 300)
def test_lensdff_run_writes_the_report_and_stops_its_stack(home: Path, tmp_path: Path) -> None:
    out = tmp_path / "report"
    command = [
        *_lensdff(),
        "run",
        "--out",
        str(out),
        "--grasps",
        "1",
        "--methods",
        ",".join(METHODS),
        "--layouts",
        "1",  # a count: layout 0 only
    ]
    env = {
        **os.environ,
        "LENSDFF_HOME": str(home),
        "LENSDFF_PLANNER_ITERATIONS": "5",
        "LENSDFF_PLANNER_INITIAL_PER_GRASP": "1",
        "LENSDFF_EVAL_WORKERS": "1",
        "PYTHONUNBUFFERED": "1",
    }
    env.pop("LENSDFF_DATA_DIR", None)  # the store in LENSDFF_HOME, as a user's would be
    # A router named in the environment (LENSDFF_ZENOH_CONNECT, after `stack up` on another
    # port, say) makes the main job use that stack: this one must start and stop its own.
    for name in RUNTIME_ENV:
        env.pop(f"LENSDFF_{name}", None)
    started = time.monotonic()
    try:
        try:
            run = subprocess.run(
                command, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S
            )
        except subprocess.TimeoutExpired as expired:
            # (TimeoutExpired holds bytes even with text=True.)
            stdout, stderr = (
                text.decode(errors="replace") if isinstance(text, bytes) else text or ""
                for text in (expired.stdout, expired.stderr)
            )
            pytest.fail(
                f"`lensdff run` did not finish in {RUN_TIMEOUT_S:g} s; stdout:\n{stdout}\n"
                f"stderr:\n{stderr[-6000:]}"
            )
        wall_s = time.monotonic() - started
        # The main job stops the stack it started before it returns (`stack down` waits for
        # each process); a trial worker may take a moment longer to notice its parent left.
        deadline = time.monotonic() + 15.0
        while (left := _processes_of(home)) and time.monotonic() < deadline:
            time.sleep(0.2)
        left_over = []
        for process in left:
            try:
                left_over.append(f"{process.pid}: {' '.join(process.cmdline())}")
            except psutil.Error:
                pass
    finally:
        _stop_what_is_left(home)
    output = f"stdout:\n{run.stdout}\nstderr:\n{run.stderr[-6000:]}"
    print(f"`lensdff run` took {wall_s:.0f} s")
    assert run.returncode == 0, output
    assert not left_over, f"the main job left processes running: {left_over}\n{output}"
    stack_state = json.loads((home / "stack" / "stack.json").read_text())
    assert stack_state["processes"] == {}, stack_state

    # It started its own stack, recorded no demo and knew which targets have none.
    assert "starting the local stack" in run.stdout, output
    assert "recorded " not in run.stdout, output
    assert "no demo for cylindrical, hook, pinch, tripod: those targets will fail" in run.stdout

    # The report folder, with the pictures of the one target lensdff planned.
    for name in ("index.html", "results.md", "success.png", "targets.png", "benchmark.json"):
        assert (out / name).stat().st_size > 0, name
    pictures = sorted(p.name for p in out.glob("*-*-*.png"))
    assert pictures == sorted(picture_name(kind, *ONLY_TARGET) for kind in ("fields", "grasp"))
    assert all((out / name).stat().st_size > 5000 for name in pictures)
    assert f"report: {out / 'results.md'}" in run.stdout

    # benchmark.json: both methods, every target once each, one grasp per target.
    bench = json.loads((out / "benchmark.json").read_text())
    assert bench["layouts"] == [0] and bench["num_grasps"] == 1
    assert list(bench["summary"]) == list(METHODS)
    targets = _targets()
    for method in METHODS:
        outcomes = [o for o in bench["outcomes"] if o["method"] == method]
        assert sorted((o["scene_seed"], o["target"]) for o in outcomes) == sorted(
            (seed, name) for seed, name, _ in targets
        )
        for outcome in outcomes:
            # An error is a typed not_found (perception saw no target, or no demo of its
            # primitive for lensdff) and leaves the target without an evaluated grasp.
            assert (outcome["error"] is None) == (len(outcome["held_s"]) == 1), outcome
            assert outcome["error"] is None or outcome["error"].startswith("not_found"), outcome
            if method == "lensdff" and outcome["primitive"] != PRIMITIVE:
                assert outcome["error"] is not None, outcome
    (lensdff_target,) = [
        o for o in bench["outcomes"] if o["method"] == "lensdff" and o["error"] is None
    ]
    assert (lensdff_target["scene_seed"], lensdff_target["target"]) == ONLY_TARGET
    assert lensdff_target["demo_id"] is not None and lensdff_target["best_grasp"] is not None

    # results.md's success table parses: a row per method, percentages that agree with
    # benchmark.json, one grasp asked for per target.
    report = (out / "results.md").read_text()
    rows = _success_rows(report)
    assert list(rows) == list(METHODS), rows
    for method, cells in rows.items():
        held = [_percent(cell) for cell in cells[:4]]  # > 3, 2, 1, 0 s
        assert held == sorted(held), (method, cells)
        summary = bench["summary"][method]
        assert cells[:4] == [
            f"{100 * summary[f'held_over_{b}s']:.1f} %" for b in ("3", "2", "1", "0")
        ]
        assert _percent(cells[4]) <= held[0] and 0 <= _percent(cells[5]) <= 100
        assert int(cells[6]) == len(targets)
    if _lensdff()[0].endswith("lensdff"):
        # The command as typed, with the settings of this run that change what it measured.
        (reproduce,) = [line for line in report.splitlines() if line.startswith("Reproduce: `")]
        assert "lensdff run --out" in reproduce
        for setting in ("LENSDFF_PLANNER_ITERATIONS=5", "LENSDFF_PLANNER_INITIAL_PER_GRASP=1"):
            assert setting in reproduce, reproduce
        assert "LENSDFF_HOME" not in reproduce
    page = (out / "index.html").read_text()
    assert all(f'src="{name}"' in page for name in pictures)

    # The last line of stdout is the summary line, fractions in [0, 1] as in the table.
    last = run.stdout.strip().splitlines()[-1]
    summary_line = SUMMARY.fullmatch(last)
    assert summary_line is not None, last
    fractions = {
        "sampler": float(summary_line["sampler"]),
        "lensdff": float(summary_line["lensdff"]),
        "lensdff0": float(summary_line["lensdff0"]),
    }
    assert all(0.0 <= value <= 1.0 for value in fractions.values()), last
    for key, (method, bucket) in {
        "sampler": ("sampler", "3"),
        "lensdff": ("lensdff", "3"),
        "lensdff0": ("lensdff", "0"),
    }.items():
        assert math.isclose(
            fractions[key], bench["summary"][method][f"held_over_{bucket}s"], abs_tol=5e-4
        )
    assert int(summary_line["grasps"]) == len(targets)


@pytest.mark.timeout(300)
def test_sigterm_during_the_main_job_stops_the_stack_it_started(home: Path) -> None:
    """A `timeout`, a CI or a job runner stopping `lensdff run` with SIGTERM leaves no
    router or service behind: the signal unwinds the job like Ctrl-C."""
    env = {**os.environ, "LENSDFF_HOME": str(home), "PYTHONUNBUFFERED": "1"}
    env.pop("LENSDFF_DATA_DIR", None)
    for name in RUNTIME_ENV:
        env.pop(f"LENSDFF_{name}", None)
    job = subprocess.Popen(
        [*_lensdff(), "run", "--out", str(home / "report")],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert job.stdout is not None
        for line in job.stdout:  # wait until the stack is up, then stop the job
            if line.startswith("stack up in"):
                break
        else:
            pytest.fail(f"`lensdff run` ended before its stack was up (exit {job.wait()})")
        assert _processes_of(home), "the stack's processes carry this LENSDFF_HOME"
        job.send_signal(signal.SIGTERM)
        assert job.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 15.0
        while _processes_of(home) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _processes_of(home), [p.cmdline() for p in _processes_of(home)]
    finally:
        if job.poll() is None:
            job.kill()
        _stop_what_is_left(home)
