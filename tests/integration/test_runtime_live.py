"""The service runtime over the real stack: router and services as separate processes."""

from __future__ import annotations

import json
import os
import random
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import make_stack
from lensdff.app.stack import LocalStack
from lensdff.shared import codec
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.errors import (
    BadRequestError,
    BusyError,
    LensdffError,
    RequestTimeoutError,
    UnavailableError,
)
from lensdff.shared.keys import SERVICES

pytestmark = pytest.mark.slow


def test_every_service_is_healthy_and_alive(stack: LocalStack, client: Client) -> None:
    for service in SERVICES:
        health = client.request(service, "health")
        assert isinstance(health, m.Health)
        assert health.service == service and health.status == "ok"
        assert health.prefix == stack.prefix
        assert {"health", "ping"} <= set(health.verbs)
        assert health.pid == stack.processes[service].pid
    tokens = client.session.liveliness().get(client.keys.liveliness_all(), timeout=2)
    alive = {str(reply.ok.key_expr).split("/")[-2] for reply in tokens if reply.ok}
    assert alive == set(SERVICES)


def test_plain_json_health_works_like_curl(client: Client) -> None:
    """What the REST plugin forwards: a JSON (or empty) body in, a JSON body out."""
    for body in (b"", b"{}", b'{"schema_version": 1}'):
        replies = list(
            client.session.get(client.keys.verb("planner", "health"), payload=body, timeout=3)
        )
        assert replies and replies[0].ok is not None
        assert str(replies[0].ok.encoding).startswith("application/json")
        assert m.Health.model_validate_json(replies[0].ok.payload.to_bytes()).service == "planner"


def test_an_ok_reply_echoes_the_request_id_only_when_one_was_sent(client: Client) -> None:
    key = client.keys.verb("evaluator", "health")
    for attachment, echoed in (
        (b'{"timeout_s": 5, "request_id": "robot-7/42"}', {"request_id": "robot-7/42"}),
        (b'{"timeout_s": 5}', None),
    ):
        reply = list(client.session.get(key, payload=b"{}", attachment=attachment, timeout=5))[0]
        assert reply.ok is not None
        got = reply.ok.attachment
        assert (json.loads(got.to_bytes()) if got is not None else None) == echoed


@pytest.mark.parametrize("size", [1_000, 1_000_000, 10_000_000])
def test_ping_echoes_payloads(client: Client, size: int) -> None:
    payload = np.random.default_rng(size).integers(0, 256, size, np.uint8)
    reply = client.request("distill", "ping", m.PingRequest(payload=payload), timeout_s=20)
    assert isinstance(reply, m.PingReply) and reply.service == "distill"
    assert np.array_equal(reply.payload, payload)


def test_unknown_key_is_unavailable_at_once(stack: LocalStack) -> None:
    with Client.connect(stack.client_settings()) as other:
        other.keys = type(other.keys)(stack.prefix + "-nobody")
        started = time.monotonic()
        with pytest.raises(UnavailableError, match="no planner service answered"):
            other.request("planner", "health", timeout_s=5)
        assert time.monotonic() - started < 2


def _malformed_payloads(count: int) -> list[bytes]:
    """Random bytes, wrong versions, wrong dtype/shape, NaN/inf, truncation, oversize."""
    rng = random.Random(7)
    good = codec.encode_frame(m.PingRequest(payload=np.arange(64, dtype=np.uint8)))
    header_len = struct.unpack_from("<I", good, 8)[0]
    cases: list[bytes] = []
    wrong_dtype = codec.encode_frame(m.PingRequest()).replace(b'"|u1"', b'"<f4"')
    templates = [
        lambda: bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))),
        lambda: b"LDFF" + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64))),
        lambda: good[: rng.randint(0, len(good) - 1)],  # truncated
        lambda: (
            good[:12]
            + good[12 : 12 + header_len].replace(b"PingRequest", b"PingRequesT")
            + good[12 + header_len :]
        ),
        lambda: json.dumps({"schema_version": rng.choice([0, 2, 99, -1])}).encode(),
        lambda: json.dumps({"payload": [1, 2, 3]}).encode(),
        lambda: json.dumps({"delay_s": rng.choice([-1, 1e9, "soon"])}).encode(),
        lambda: rng.choice(
            [b'{"delay_s": NaN}', b'{"delay_s": Infinity}', b'{"delay_s": -Infinity}']
        ),
        lambda: json.dumps({"nonsense": rng.random()}).encode(),
        lambda: wrong_dtype,
        lambda: good.replace(b'"shape":[64]', b'"shape":[8,8]'),
        lambda: good.replace(b'"shape":[64]', b'"shape":[65]'),
        lambda: "😀 ünïcode ≠ json".encode(),
        lambda: bytes(2_000_000),  # over the 1 MB limit this test's planner is given
    ]
    for i in range(count):
        cases.append(templates[i % len(templates)]())
    return cases


def test_200_malformed_requests_get_typed_bad_request(tmp_path) -> None:
    local = make_stack(tmp_path, services=("planner",), env={"LENSDFF_MAX_PAYLOAD": "ping=1MB"})
    local.up(timeout_s=120)
    try:
        with local.connect() as client:
            cases = _malformed_payloads(200)
            for payload in cases:
                with pytest.raises(BadRequestError) as raised:
                    client.request_bytes("planner", "ping", payload, timeout_s=5)
                assert raised.value.service == "planner" and raised.value.message
            reply = client.request("planner", "ping", m.PingRequest(payload=np.ones(3, np.uint8)))
            assert isinstance(reply, m.PingReply) and reply.payload.tolist() == [1, 1, 1]
            oversize = client_error(client, bytes(2_000_000))
            assert "exceeds the 1000000-byte limit" in oversize.message
        assert local.processes["planner"].alive()
        # The service's log says why a caller was refused (a line per request, no trace).
        with open(local.processes["planner"].log_path) as log:
            text = log.read()
        assert text.count("planner/ping refused a bad request") >= len(cases)
        assert "Traceback" not in text
    finally:
        local.down()


def client_error(client: Client, payload: bytes) -> LensdffError:
    try:
        client.request_bytes("planner", "ping", payload, timeout_s=5)
    except LensdffError as error:
        return error
    raise AssertionError("expected an error")


def test_nan_and_inf_in_arrays_are_bad_requests(client: Client) -> None:
    """A verb whose request has finite-only arrays: the codec refuses before any handler."""
    observation = m.Observation(
        rgb=np.zeros((4, 4, 3), np.uint8),
        depth_m=np.ones((4, 4), np.float32),
        K=np.eye(3),
        T_world_camera=np.eye(4),
    )
    frame = codec.encode_frame(m.PerceiveRequest(observation=observation, prompt="mug"))
    poisoned = frame.replace(
        np.ones(16, np.float32).tobytes(), np.full(16, np.nan, np.float32).tobytes()
    )
    with pytest.raises(BadRequestError, match="NaN or inf"):
        codec.decode(poisoned, m.PerceiveRequest)


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    """A planner with one worker and one queue slot (capacity 2), ping limited to 1 MB."""
    local = make_stack(
        tmp_path_factory.mktemp("one-worker"),
        services=("planner",),
        env={
            "LENSDFF_WORKERS": "1",
            "LENSDFF_QUEUE_SIZE": "1",
            "LENSDFF_MAX_PAYLOAD": "ping=1MB",
        },
    )
    local.up(timeout_s=120)
    try:
        yield local
    finally:
        local.down()


def _call(target: Callable[[], object]) -> tuple[threading.Thread, dict[str, object]]:
    """Run `target` in a thread; its reply or typed error lands in the dict."""
    outcome: dict[str, object] = {}

    def run() -> None:
        try:
            outcome["reply"] = target()
        except LensdffError as error:
            outcome["error"] = error
        outcome["finished"] = time.monotonic()

    thread = threading.Thread(target=run)
    thread.start()
    return thread, outcome


def test_full_queue_is_busy_at_once_and_oversize_is_bad_request_before_admission(
    one_worker: LocalStack,
) -> None:
    """The worker and the queue slot held by two pings (each ending at its 2.5 s
    deadline): a third request is `busy` at once; an oversize one is `bad_request` at once,
    not `busy`, and takes no slot (its size is checked when it arrives)."""
    with one_worker.connect() as client:
        holders = [
            _call(
                lambda: client.request("planner", "ping", m.PingRequest(delay_s=10), timeout_s=2.5)
            )
            for _ in range(2)
        ]
        time.sleep(0.5)
        started = time.monotonic()
        with pytest.raises(BusyError, match="at capacity"):
            client.request("planner", "ping", m.PingRequest(), timeout_s=10)
        assert time.monotonic() - started < 1.0
        started = time.monotonic()
        with pytest.raises(BadRequestError, match="exceeds the 1000000-byte limit"):
            client.request_bytes("planner", "ping", bytes(2_000_000), timeout_s=10)
        assert time.monotonic() - started < 1.0
        health = client.request("planner", "health")  # answered even while saturated
        assert isinstance(health, m.Health) and health.queue_depth == 2
        for thread, outcome in holders:
            thread.join(timeout=10)
            assert isinstance(outcome.get("error"), RequestTimeoutError), outcome


def test_an_expired_request_frees_its_worker_within_a_second(one_worker: LocalStack) -> None:
    """A 10 s ping sent with timeout_s=1 stops at its deadline: the one worker serves the
    next request at once instead of 9 s later."""
    with one_worker.connect() as client:
        started = time.monotonic()
        with pytest.raises(RequestTimeoutError):
            client.request("planner", "ping", m.PingRequest(delay_s=10), timeout_s=1)
        assert time.monotonic() - started < 1.5
        reply = client.request("planner", "ping", m.PingRequest(), timeout_s=3)
        assert isinstance(reply, m.PingReply)
        assert time.monotonic() - started < 2.0
        health = client.request("planner", "health")
        assert isinstance(health, m.Health) and health.queue_depth == 0


def test_a_request_that_expired_in_the_queue_is_answered_timeout_not_run(
    one_worker: LocalStack,
) -> None:
    """A request whose own deadline (0.5 s, from its attachment) passed while it waited
    behind a 2 s one is answered `timeout` without its handler running. Sent as a bare
    get that waits 5 s, so the caller hears the service's answer."""
    with one_worker.connect() as client:
        holder, held = _call(
            lambda: client.request("planner", "ping", m.PingRequest(delay_s=10), timeout_s=2)
        )
        time.sleep(0.3)
        started = time.monotonic()
        replies = list(
            client.session.get(
                client.keys.verb("planner", "ping"),
                payload=b"{}",
                attachment=b'{"timeout_s": 0.5}',
                timeout=5,
            )
        )
        waited = time.monotonic() - started
        assert len(replies) == 1 and replies[0].err is not None
        error = m.ErrorReply.model_validate_json(replies[0].err.payload.to_bytes())
        assert error.code == "timeout", error
        assert "in the queue, past its deadline" in error.message and "not run" in error.message
        assert 1.0 < waited < 3.0  # answered when the worker came free, at the 2 s one's end
        holder.join(timeout=10)
        assert isinstance(held.get("error"), RequestTimeoutError), held
    log = Path(one_worker.processes["planner"].log_path).read_text()
    assert "planner/ping expired in the queue" in log


def test_an_expired_evaluate_frees_the_trial_workers(client: Client) -> None:
    """40 held trials (~20 s on two trial workers) asked with timeout_s=1.5: the
    evaluator stops at the deadline, so a one-trial evaluate right after is answered at
    once, not behind the 38 or so trials nobody waits for."""
    from grasps import can_wrap

    scene = client.request(
        "evaluator", "scene", m.SceneRequest(seed=3, objects=["soup can"], n_objects=1)
    )
    assert isinstance(scene, m.SceneReply)
    held = m.EvaluateRequest(
        scene=scene.scene, target="soup can", grasps=[can_wrap(scene.scene)] * 40
    )
    started = time.monotonic()
    with pytest.raises(RequestTimeoutError):
        client.request("evaluator", "evaluate", held, timeout_s=1.5)
    timed_out = time.monotonic()
    assert timed_out - started < 2.0
    missed = can_wrap(scene.scene, offset_world=np.array([-0.10, 0.0, 0.0]))
    reply = client.request(
        "evaluator",
        "evaluate",
        m.EvaluateRequest(scene=scene.scene, target="soup can", grasps=[missed]),
        timeout_s=10,
    )
    assert isinstance(reply, m.EvaluateReply) and reply.results[0].held_s == 0.0
    assert time.monotonic() - timed_out < 1.5


def test_service_killed_mid_request_gives_typed_error_not_hang(private_stack: LocalStack) -> None:
    private_stack.up(timeout_s=120)
    with private_stack.connect() as client:
        outcome: dict[str, object] = {}

        def call() -> None:
            started = time.monotonic()
            try:
                client.request("planner", "ping", m.PingRequest(delay_s=20), timeout_s=4)
                outcome["error"] = None
            except LensdffError as error:
                outcome["error"] = error
            outcome["elapsed"] = time.monotonic() - started

        caller = threading.Thread(target=call)
        caller.start()
        time.sleep(1.0)
        private_stack.kill("planner")
        caller.join(timeout=10)
        assert not caller.is_alive(), "the client hung"
        assert isinstance(outcome["error"], (UnavailableError, RequestTimeoutError))
        assert outcome["elapsed"] <= 4.5
        # And a caller after the kill is told at once that nobody serves it.
        with pytest.raises(UnavailableError):
            client.request("planner", "health", timeout_s=3)
        private_stack.start("planner")
        private_stack.wait_healthy(60)
        assert isinstance(client.request("planner", "health"), m.Health)


def test_sigterm_lets_in_flight_requests_finish(private_stack: LocalStack) -> None:
    private_stack.up(timeout_s=120)
    with private_stack.connect() as client:
        result: dict[str, object] = {}
        caller = threading.Thread(
            target=lambda: result.update(
                reply=client.request("planner", "ping", m.PingRequest(delay_s=1.5), timeout_s=10)
            )
        )
        caller.start()
        time.sleep(0.5)
        private_stack.kill("planner", signal.SIGTERM)
        caller.join(timeout=10)
    # ping's delay wakes on shutdown, so the reply comes early but it does come.
    assert isinstance(result.get("reply"), m.PingReply)
    assert "planner stopped" in open(private_stack.processes["planner"].log_path).read()


def test_service_waits_for_a_late_router(tmp_path) -> None:
    """Services may start before the router (containers start in any order)."""
    local = make_stack(tmp_path, services=("planner",))
    local.run_dir.mkdir(parents=True, exist_ok=True)
    try:
        local.start("planner")
        time.sleep(1.5)
        assert local.processes["planner"].alive()
        local.start("router")
        health = local.wait_healthy(60)
        assert health["planner"].status == "ok"
    finally:
        local.down()


def test_stack_cli_up_health_down(tmp_path) -> None:
    from lensdff.app.stack import free_port

    port = str(free_port())
    env = {
        **os.environ,
        "LENSDFF_HOME": str(tmp_path),
        "LENSDFF_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}",
    }
    lensdff = [sys.executable, "-m", "lensdff.app.cli"]

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*lensdff, *args], env=env, capture_output=True, text=True, timeout=200
        )

    up = run("stack", "up", "--port", port)
    try:
        assert up.returncode == 0, up.stdout + up.stderr
        health = run("health")
        assert health.returncode == 0, health.stdout + health.stderr
        for service in SERVICES:
            assert f"{service}  " in health.stdout and "ok" in health.stdout
        ping = run("ping", "evaluator", "--size", "1MB", "--count", "3")
        assert ping.returncode == 0 and "rtt_median_ms=" in ping.stdout
    finally:
        down = run("stack", "down")
    assert down.returncode == 0 and "stopped" in down.stdout
    missing = run("health", "--timeout-s", "1")
    assert missing.returncode != 0


def test_zenoh_query_with_no_reply_finishes(client: Client) -> None:
    """Wildcard health over all services: each one answers, and the query finishes."""
    started = time.monotonic()
    replies = list(
        client.session.get(
            f"{client.keys.prefix}/*/health", timeout=5, target=zenoh.QueryTarget.ALL
        )
    )
    assert len([r for r in replies if r.ok]) == len(SERVICES)
    assert time.monotonic() - started < 4


def test_pipeline_commands_use_the_stack_behind_a_named_router(stack: LocalStack) -> None:
    """`lensdff run`/`benchmark`/`tune` with `--connect` work on that router's services
    (a compose stack, other hosts) and leave them running; a router without them is a
    typed error naming the missing service."""
    from argparse import Namespace

    from lensdff.app.main_job import pipeline_client

    args = Namespace(zenoh_connect=stack.endpoint, prefix=stack.prefix, run_dir=None)
    with pipeline_client(args) as remote:
        tau = remote.request("distill", "tau", m.TauRequest(backend="embedded-minilm-v1@1"))
        assert isinstance(tau, m.TauReply) and tau.backend == "embedded-minilm-v1"
    assert all(p.alive() for p in stack.processes.values())  # not stopped
    wrong = Namespace(zenoh_connect=stack.endpoint, prefix="no-such-stack", run_dir=None)
    with pytest.raises(UnavailableError, match="no perception service answers through"):
        with pipeline_client(wrong):
            pass


def test_a_partly_dead_local_stack_is_stopped_before_a_new_one_starts(
    tmp_path, monkeypatch
) -> None:
    """`lensdff run` finding a stack with a dead member stops its survivors first, so no
    forgotten service answers beside the new stack's."""
    from argparse import Namespace

    from lensdff.app.main_job import pipeline_client

    monkeypatch.setenv("LENSDFF_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("LENSDFF_ZENOH_CONNECT", raising=False)
    old = make_stack(tmp_path / "run", services=("distill",))
    old.up(timeout_s=120)
    old.save()
    survivors = [p for name, p in old.processes.items() if name != "distill"]
    old.kill("distill")
    args = Namespace(run_dir=tmp_path / "run", zenoh_connect=None)
    try:
        with pipeline_client(args) as client:
            assert survivors and not any(p.alive() for p in survivors)  # the old router too
            new = LocalStack.load(tmp_path / "run")
            assert new is not None and new.processes
            assert all(p.alive() for p in new.processes.values())
            assert isinstance(client.request("distill", "health"), m.Health)
        assert not any(p.alive() for p in new.processes.values())  # started here: stopped
    finally:
        old.down()
