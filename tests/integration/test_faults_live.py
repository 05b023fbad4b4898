"""Faults injected into the live stack: kill -9, a router restart, a hung dependency, a
full disk, a read-only data directory, and a queue that cannot finish in time.

Every caller must get a typed error within its timeout, the restarted process must
serve again, and the demo store must keep every acknowledged demo and nothing partial.
"""

from __future__ import annotations

import os
import resource
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import make_stack
from lensdff.app.stack import LocalStack
from lensdff.distill.domain import MINILM_BACKEND
from lensdff.distill.store import DB_FILENAME
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.errors import (
    BusyError,
    LensdffError,
    RequestTimeoutError,
    UnavailableError,
)
from lensdff.shared.keys import SERVICES
from lensdff.shared.sim.camera import observe, test_views
from lensdff.shared.sim.scene import make_scene

pytestmark = pytest.mark.slow

FEATURE_DIM = 384  # the MiniLM backend's feature dimension (distill checks it)


@dataclass(frozen=True)
class FaultConfig:
    caller_timeout_s: float = 6.0  # the demo adders' timeout (an add takes < 1 s)
    # kill -9 mid-request: 3 callers on a service's 2 workers ask for `ping_work_s` of
    # work each, so unkilled the last one (queued behind the two) would be answered after
    # 2 x 4 s = 8 s, well inside their 15 s timeout: an error can only come from the kill.
    kill_callers: int = 3
    ping_work_s: float = 4.0
    kill_caller_timeout_s: float = 15.0
    kill_after_s: float = 1.0
    # The lost reply is reported this soon after the kill (the query ends with no reply
    # once the killed process's link closes: 0.01-0.06 s measured): before any ping could
    # have been answered (`ping_work_s` - `kill_after_s` = 3 s), long before the timeout.
    kill_detected_within_s: float = 2.0
    reconnect_within_s: float = 10.0
    demo_points: int = 3000  # synthetic demo size: ~2.4 MB of float16 features


CONFIG = FaultConfig()


@pytest.fixture(scope="module")
def faults_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    local = make_stack(tmp_path_factory.mktemp("faults"))
    local.up(timeout_s=180)
    try:
        yield local
    finally:
        local.down()


@pytest.fixture(scope="module")
def faults_client(faults_stack: LocalStack) -> Iterator[Client]:
    with faults_stack.connect() as connected:
        yield connected


def synthetic_demo(seed: int, points: int = CONFIG.demo_points) -> m.DemoAddRequest:
    """A demo of a 4 cm sphere with random unit features (the store checks structure)."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(points, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    features = rng.normal(size=(points, FEATURE_DIM)).astype(np.float32)
    features /= np.linalg.norm(features, axis=1, keepdims=True)
    language = rng.normal(size=FEATURE_DIM).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [0.0, -0.12, 0.05]
    return m.DemoAddRequest(
        object_name=f"sphere {seed}",
        prompt="a ball",
        primitive="tripod",
        backend=MINILM_BACKEND,
        language_feature=language / np.linalg.norm(language),
        views=[
            m.ObjectCloud(
                points_world=0.04 * normals + np.array([0, 0, 0.05], np.float32),
                normals_world=normals,
                colors_rgb=rng.integers(0, 256, (points, 3), dtype=np.uint8),
                features=features.astype(np.float16),
            )
        ],
        grasp=m.Grasp(
            primitive="tripod",
            T_world_palm=T,
            joints_pre_rad=np.zeros(m.NUM_HAND_JOINTS),
            joints_target_rad=np.full(m.NUM_HAND_JOINTS, 0.3),
        ),
        voxel_m=0.001,
    )


def call_in_thread(call: Callable[[], object]) -> tuple[threading.Thread, dict[str, Any]]:
    """Run `call` on a thread; its outcome gets the reply or typed error, and when."""
    outcome: dict[str, Any] = {}

    def run() -> None:
        started = time.monotonic()
        try:
            outcome["reply"] = call()
        except LensdffError as error:
            outcome["error"] = error
        finished = time.monotonic()
        outcome["finished"], outcome["elapsed"] = finished, finished - started

    thread = threading.Thread(target=run)
    thread.start()
    return thread, outcome


def wait_serving(client: Client, service: str, within_s: float) -> float:
    """Seconds until `service` answers health (fails after `within_s`)."""
    started = time.monotonic()
    while True:
        try:
            client.request(service, "health", timeout_s=1.0)
            return time.monotonic() - started
        except LensdffError:
            if time.monotonic() - started > within_s:
                raise
            time.sleep(0.1)


# ---- kill -9 ------------------------------------------------------------------------------
SCENE_SEED = 2000  # the scene of tests/integration/test_pipeline_live.py
SCENE_OBJECTS = ("soup can", "sugar box", "plum")


def assert_own_verb_serves(client: Client, service: str) -> None:
    """One of `service`'s own verbs (not health or ping), sent a valid request, answers
    with a valid reply."""
    if service == "evaluator":
        made = client.request(
            "evaluator",
            "scene",
            m.SceneRequest(seed=SCENE_SEED, objects=list(SCENE_OBJECTS)),
            timeout_s=60,
        )
        assert isinstance(made, m.SceneReply)
        assert {o.name for o in made.scene.objects} == set(SCENE_OBJECTS)
    elif service == "perception":
        scene = make_scene(SCENE_SEED, list(SCENE_OBJECTS), n_objects=3)
        (view,) = observe(scene, test_views(scene, "soup can")[:1])
        seen = client.request(
            "perception",
            "perceive",
            m.PerceiveRequest(observation=view, prompt="the soup can"),
            timeout_s=60,
        )
        assert isinstance(seen, m.PerceiveReply)
        can = next(o for o in scene.objects if o.name == "soup can")
        centre = seen.cloud.points_world.mean(axis=0)
        assert np.linalg.norm(centre[:2] - can.T_world_object[:2, 3]) < 0.05
        assert seen.cloud.features.shape[1] == FEATURE_DIM and seen.mask.sum() > 100
    elif service == "distill":
        listed = client.request("distill", "demos/list", m.DemoListRequest(), timeout_s=30)
        assert isinstance(listed, m.DemoList)
    elif service == "planner":
        sampled = _sample_tripod(client, timeout_s=60)
        assert isinstance(sampled, m.GraspReply) and len(sampled.grasps) == 4
        assert all(g.primitive == "tripod" for g in sampled.grasps)
    else:
        raise AssertionError(f"no own-verb check for {service}")


def _sample_tripod(client: Client, timeout_s: float) -> m.Message:
    """The planner's cheapest own verb: 4 tripod grasps sampled on a random blob."""
    return client.request(
        "planner",
        "sample",
        m.SampleRequest(
            primitive="tripod",
            points_world=np.random.default_rng(0).normal(0, 0.03, (200, 3)).astype(np.float32),
            num_grasps=4,
        ),
        timeout_s=timeout_s,
    )


@pytest.mark.parametrize("service", SERVICES)
def test_kill_9_mid_request_gives_typed_errors_and_restart_serves(
    faults_stack: LocalStack, faults_client: Client, service: str
) -> None:
    callers = [
        call_in_thread(
            lambda: faults_client.request(
                service,
                "ping",
                m.PingRequest(delay_s=CONFIG.ping_work_s),
                timeout_s=CONFIG.kill_caller_timeout_s,
            )
        )
        for _ in range(CONFIG.kill_callers)
    ]
    time.sleep(CONFIG.kill_after_s)
    killed_at = time.monotonic()
    faults_stack.kill(service)
    for thread, outcome in callers:
        thread.join(timeout=CONFIG.kill_caller_timeout_s + 5)
        assert not thread.is_alive(), f"a caller of {service} hung"
        error = outcome.get("error")
        # The lost reply is a typed `unavailable` (not `busy`, not `timeout`, not a reply) ...
        assert isinstance(error, UnavailableError) and not isinstance(error, BusyError), outcome
        assert error.code == "unavailable", outcome
        assert f"no {service} service answered" in error.message, outcome
        # ... that comes after the kill, because of it, and long before the timeout.
        after_kill_s = outcome["finished"] - killed_at
        print(f"{service}: {error.code} {after_kill_s:.3f} s after the kill")
        assert 0 <= after_kill_s <= CONFIG.kill_detected_within_s, outcome
    with pytest.raises(UnavailableError):
        faults_client.request(service, "health", timeout_s=3)
    faults_stack.start(service)
    faults_stack.wait_healthy(120, services=[service])
    health = faults_client.request(service, "health")
    assert isinstance(health, m.Health) and health.pid == faults_stack.processes[service].pid
    reply = faults_client.request(
        service, "ping", m.PingRequest(payload=np.arange(5, dtype=np.uint8))
    )
    assert isinstance(reply, m.PingReply) and reply.payload.tolist() == [0, 1, 2, 3, 4]
    assert_own_verb_serves(faults_client, service)


def test_distill_killed_during_adds_keeps_every_acknowledged_demo(
    faults_stack: LocalStack, faults_client: Client
) -> None:
    acknowledged: list[str] = []
    errors: list[LensdffError] = []
    stop = threading.Event()

    def adder(first_seed: int) -> None:
        seed = first_seed
        while not stop.is_set():
            try:
                reply = faults_client.request(
                    "distill", "demos/add", synthetic_demo(seed), timeout_s=CONFIG.caller_timeout_s
                )
                assert isinstance(reply, m.DemoAddReply)
                acknowledged.append(reply.demo.demo_id)
            except LensdffError as error:
                errors.append(error)
                return
            seed += 2

    adders = [threading.Thread(target=adder, args=(s,)) for s in (100, 101)]
    for thread in adders:
        thread.start()
    deadline = time.monotonic() + 60
    while len(acknowledged) < 4 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(acknowledged) >= 4, f"adds too slow or failing: {errors}"
    faults_stack.kill("distill")
    stop.set()
    for thread in adders:
        thread.join(timeout=CONFIG.caller_timeout_s + 5)
        assert not thread.is_alive()
    assert all(isinstance(e, (UnavailableError, RequestTimeoutError)) for e in errors), errors
    before_kill = list(acknowledged)

    faults_stack.start("distill")
    faults_stack.wait_healthy(120, services=["distill"])
    listed = faults_client.request("distill", "demos/list", m.DemoListRequest(primitive="tripod"))
    assert isinstance(listed, m.DemoList)
    stored = {d.demo_id for d in listed.demos}
    assert set(before_kill) <= stored, f"lost acknowledged demos: {set(before_kill) - stored}"
    # At most the requests in flight at the kill were stored without their reply arriving.
    assert len(stored - set(before_kill)) <= len(adders)
    for demo_id in stored:  # nothing half-written: every stored demo reads back whole
        got = faults_client.request("distill", "demos/get", m.DemoGetRequest(demo_id=demo_id))
        assert isinstance(got, m.DemoGetReply) and got.demo.demo_id == demo_id
        assert got.cloud.points_world.shape[0] == got.demo.num_points > 0
        assert got.cloud.features.shape == (got.demo.num_points, FEATURE_DIM)
    database = sqlite3.connect(
        f"file:{faults_stack.run_dir / 'data' / DB_FILENAME}?mode=ro", uri=True
    )
    try:
        assert database.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        database.close()


# ---- router restart -----------------------------------------------------------------------
def test_router_restart_services_and_clients_reconnect_within_10_s(
    faults_stack: LocalStack, faults_client: Client
) -> None:
    faults_stack.kill("router")
    with pytest.raises(LensdffError):
        faults_client.request("planner", "health", timeout_s=2)
    faults_stack.start("router")
    started = time.monotonic()
    for service in SERVICES:  # the same client session, the same service processes
        wait_serving(faults_client, service, within_s=CONFIG.reconnect_within_s)
    assert time.monotonic() - started <= CONFIG.reconnect_within_s
    for service in SERVICES:
        assert faults_stack.processes[service].alive()
    reply = faults_client.request("distill", "demos/list", m.DemoListRequest())
    assert isinstance(reply, m.DemoList)


# ---- a hung dependency ---------------------------------------------------------------------
def test_hung_perception_makes_grasp_unavailable_in_time_and_planner_keeps_serving(
    faults_stack: LocalStack, faults_client: Client
) -> None:
    scene = make_scene(2000, ["soup can", "sugar box", "plum"], n_objects=3)
    views = observe(scene, test_views(scene, "plum")[:1])
    request = m.GraspRequest(prompt="the plum", primitive="tripod", observations=views)
    perception_pid = faults_stack.processes["perception"].pid
    os.kill(perception_pid, signal.SIGSTOP)  # alive, connected, never answers: "slow"
    try:
        timeout_s = 8.0
        grasp, outcome = call_in_thread(
            lambda: faults_client.request("planner", "grasp", request, timeout_s=timeout_s)
        )
        time.sleep(1.0)
        # While grasp waits on perception, the planner's other verbs still answer.
        sampled = _sample_tripod(faults_client, timeout_s=20)
        assert isinstance(sampled, m.GraspReply) and len(sampled.grasps) == 4
        assert isinstance(faults_client.request("planner", "health", timeout_s=2), m.Health)
        grasp.join(timeout=timeout_s + 5)
        assert not grasp.is_alive()
        error = outcome.get("error")
        assert isinstance(error, UnavailableError) and not isinstance(error, BusyError), outcome
        assert "perception" in error.message and error.service == "planner"
        assert outcome["elapsed"] < timeout_s  # the planner answered, not the caller's timer
    finally:
        os.kill(perception_pid, signal.SIGCONT)
    wait_serving(faults_client, "perception", within_s=30)
    assert faults_stack.processes["perception"].pid == perception_pid


# ---- the demo store's disk ----------------------------------------------------------------
def test_full_disk_refuses_demo_add_clearly_and_store_stays_readable(
    faults_stack: LocalStack, faults_client: Client
) -> None:
    """RLIMIT_FSIZE on the live distill: every write past the limit fails with EFBIG,
    which is what SQLite sees on a full disk (root obeys it; Python ignores SIGXFSZ)."""
    first = faults_client.request("distill", "demos/add", synthetic_demo(7), timeout_s=30)
    assert isinstance(first, m.DemoAddReply)
    pid = faults_stack.processes["distill"].pid
    log_size = Path(faults_stack.processes["distill"].log_path).stat().st_size
    limit = log_size + 256 * 1024  # room for its log, not for a ~2.4 MB demo
    previous = resource.prlimit(pid, resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
    try:
        with pytest.raises(UnavailableError) as refused:
            faults_client.request("distill", "demos/add", synthetic_demo(8), timeout_s=30)
        assert "cannot write demo store" in refused.value.message
        assert "nothing was written" in refused.value.message
        listed = faults_client.request("distill", "demos/list", m.DemoListRequest())
        assert isinstance(listed, m.DemoList)
        assert first.demo.demo_id in {d.demo_id for d in listed.demos}
        assert not any(d.object_name == "sphere 8" for d in listed.demos)
        got = faults_client.request(
            "distill", "demos/get", m.DemoGetRequest(demo_id=first.demo.demo_id)
        )
        assert isinstance(got, m.DemoGetReply) and got.demo.num_points == first.demo.num_points
    finally:
        resource.prlimit(pid, resource.RLIMIT_FSIZE, previous)
    again = faults_client.request("distill", "demos/add", synthetic_demo(8), timeout_s=30)
    assert isinstance(again, m.DemoAddReply)  # space back: the same add now works


# Drops every capability (root then obeys file modes), then runs the distill service.
_DISTILL_WITHOUT_CAPABILITIES = """
import ctypes, runpy, sys
header = (ctypes.c_uint32 * 2)(0x20080522, 0)
if ctypes.CDLL(None, use_errno=True).capset(header, (ctypes.c_uint32 * 6)()) != 0:
    sys.exit("capset failed")
sys.argv = ["lensdff-distill"]
runpy.run_module("lensdff.distill.service", run_name="__main__")
"""


def test_read_only_data_dir_refuses_demo_add_clearly_and_stays_readable(
    faults_stack: LocalStack, faults_client: Client
) -> None:
    """The live distill restarted on a read-only data directory, as a non-root user would
    see it (capabilities dropped, since the tests run as root)."""
    listed = faults_client.request("distill", "demos/list", m.DemoListRequest())
    assert isinstance(listed, m.DemoList) and listed.demos
    faults_stack.kill("distill", signal.SIGTERM)
    data_dir = faults_stack.run_dir / "data"
    modes = {path: path.stat().st_mode for path in [data_dir, *data_dir.iterdir()]}
    for path in modes:
        path.chmod(0o555 if path.is_dir() else 0o444)
    log_path = faults_stack.run_dir / "distill-read-only.log"
    # Zenoh's shared-memory transport silently drops messages over ~64 KB between this
    # capability-less process and the root ones (requests time out): off for this one.
    no_shm = faults_stack.run_dir / "no-shm.json5"
    no_shm.write_text("{transport: {shared_memory: {enabled: false}}}")
    with open(log_path, "ab") as log:
        distill = subprocess.Popen(
            [sys.executable, "-c", _DISTILL_WITHOUT_CAPABILITIES],
            env={**faults_stack.process_env(), "LENSDFF_ZENOH_CONFIG": str(no_shm)},
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        wait_serving(faults_client, "distill", within_s=60)
        health = faults_client.request("distill", "health")
        assert isinstance(health, m.Health) and health.pid == distill.pid
        with pytest.raises(UnavailableError, match="read-only"):
            faults_client.request("distill", "demos/add", synthetic_demo(9), timeout_s=30)
        after = faults_client.request("distill", "demos/list", m.DemoListRequest())
        assert isinstance(after, m.DemoList)
        assert {d.demo_id for d in after.demos} == {d.demo_id for d in listed.demos}
        got = faults_client.request(
            "distill", "demos/get", m.DemoGetRequest(demo_id=listed.demos[0].demo_id)
        )
        assert isinstance(got, m.DemoGetReply)
    finally:
        distill.terminate()
        distill.wait(timeout=20)
        for path, mode in modes.items():
            path.chmod(mode)
    faults_stack.start("distill")
    faults_stack.wait_healthy(120, services=["distill"])


# ---- backpressure -------------------------------------------------------------------------
def test_work_that_cannot_finish_before_the_callers_timeout_is_refused_at_once(
    tmp_path: Path,
) -> None:
    local = make_stack(
        tmp_path, services=("planner",), env={"LENSDFF_WORKERS": "1", "LENSDFF_QUEUE_SIZE": "8"}
    )
    local.up(timeout_s=120)
    try:
        with local.connect() as client:
            # One 2 s ping teaches the planner what a ping of that kind costs.
            client.request("planner", "ping", m.PingRequest(delay_s=2.0), timeout_s=10)
            busy_worker, _ = call_in_thread(
                lambda: client.request("planner", "ping", m.PingRequest(delay_s=2.0), timeout_s=10)
            )
            time.sleep(0.3)
            started = time.monotonic()
            with pytest.raises(BusyError, match="within the caller's timeout"):
                client.request("planner", "ping", m.PingRequest(delay_s=2.0), timeout_s=1.5)
            assert time.monotonic() - started < 0.5  # refused at once, not after 1.5 s
            # A caller who can wait is queued and answered.
            patient = client.request("planner", "ping", m.PingRequest(delay_s=2.0), timeout_s=10)
            assert isinstance(patient, m.PingReply)
            busy_worker.join(timeout=10)
    finally:
        local.down()
