"""Two instances of one service share its requests (the live stack: two evaluator
processes under one prefix; the client's logic in detail: tests/shared/
test_client_instances.py).

Each instance has one worker and room for three requests waiting (capacity 4), so a
burst of four fits on one instance when the other is killed, and four held requests make
an instance refuse the next with `busy`.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from conftest import make_stack
from lensdff.app.stack import LocalStack
from lensdff.shared import messages as m
from lensdff.shared.client import Client, RequestMeta, RequestTrace
from lensdff.shared.codec import encode
from lensdff.shared.health import main as health_main

pytestmark = pytest.mark.slow

CAPACITY = 4  # LENSDFF_WORKERS=1 + LENSDFF_QUEUE_SIZE=3
HOLD_S = 1.5  # each of the requests that fill one instance for the busy test
BURST_DELAY_S = 1.5  # each request of the kill burst: unkilled, 2 per instance = 3 s
BURST_TIMEOUT_S = 20.0  # the killed instance's two, retried behind the other's: ~6 s


@pytest.fixture(scope="module")
def two_evaluators(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    local = make_stack(
        tmp_path_factory.mktemp("instances"),
        services=("evaluator",),
        env={"LENSDFF_WORKERS": "1", "LENSDFF_QUEUE_SIZE": "3", "LENSDFF_EVAL_WORKERS": "1"},
    )
    local.instances = {"evaluator": 2}
    local.up(timeout_s=180)
    try:
        yield local
    finally:
        local.down()


@pytest.fixture(scope="module")
def client(two_evaluators: LocalStack) -> Iterator[Client]:
    with two_evaluators.connect() as connected:
        yield connected


def instance_ids(stack: LocalStack, client: Client) -> dict[str, str]:
    """Process name -> instance id, from every instance's health reply (by pid)."""
    by_pid = {h.pid: h.instance_id for h, _rtt in client.health_all("evaluator")}
    return {name: by_pid[p.pid] for name, p in stack.processes.items() if p.pid in by_pid}


def queue_depths(client: Client) -> dict[str, int]:
    return {h.instance_id: h.queue_depth for h, _rtt in client.health_all("evaluator")}


def wait_for(condition: Callable[[], bool], within_s: float = 10.0) -> None:
    deadline = time.monotonic() + within_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)


def test_both_instances_receive_requests_and_health_lists_each(
    two_evaluators: LocalStack, client: Client, capsys: pytest.CaptureFixture[str]
) -> None:
    ids = instance_ids(two_evaluators, client)
    assert set(ids) == {"evaluator", "evaluator-2"} and len(set(ids.values())) == 2
    answered = []
    for _ in range(6):
        trace = RequestTrace()
        reply = client.request("evaluator", "ping", m.PingRequest(), trace=trace)
        assert isinstance(reply, m.PingReply) and trace.ok_replies() == 1
        answered.append(trace.instance_id)
    assert {answered.count(i) for i in ids.values()} == {3}  # round robin
    assert sorted(s.answered for s in client.instances("evaluator")) == [3, 3]
    # `lensdff health` lists every instance: its id, queue and uptime.
    code = health_main(
        ["--connect", two_evaluators.endpoint, "--prefix", two_evaluators.prefix, "evaluator"]
    )
    printed = capsys.readouterr().out
    assert code == 0
    lines = [line for line in printed.splitlines() if line.startswith("evaluator ")]
    assert sorted(line.split()[1] for line in lines) == sorted(ids.values())
    assert all("0/4" in line for line in lines)


def test_busy_from_one_instance_is_retried_on_the_other(
    two_evaluators: LocalStack, client: Client
) -> None:
    held_id = instance_ids(two_evaluators, client)["evaluator"]
    key = client.keys.instance_verb("evaluator", held_id, "ping")
    payload, encoding = encode(m.PingRequest(delay_s=HOLD_S))
    replies: list[int] = []

    def hold() -> None:  # straight to the held instance's own key, as a client would
        got = client.session.get(
            key, payload=payload, encoding=encoding, timeout=15, attachment=RequestMeta(15).encode()
        )
        replies.append(sum(1 for r in got if r.ok is not None))

    holders = [threading.Thread(target=hold) for _ in range(CAPACITY)]
    for thread in holders:
        thread.start()
    wait_for(lambda: queue_depths(client).get(held_id) == CAPACITY)
    # Two requests: round robin sends one of them to the held instance first.
    traces = [RequestTrace(), RequestTrace()]
    for trace in traces:
        reply = client.request("evaluator", "ping", m.PingRequest(), timeout_s=5, trace=trace)
        assert isinstance(reply, m.PingReply)
    retried = [t for t in traces if t.attempts[0] == (held_id, "busy")]
    assert len(retried) == 1, [t.attempts for t in traces]
    (trace,) = retried
    assert len(trace.attempts) == 2 and trace.attempts[1][1] == "ok"
    assert trace.instance_id != held_id and trace.ok_replies() == 1
    for thread in holders:
        thread.join(timeout=15)
    assert replies == [1] * CAPACITY


def test_killing_one_instance_mid_burst_loses_no_request(
    two_evaluators: LocalStack, client: Client
) -> None:
    ids = instance_ids(two_evaluators, client)
    killed_id = ids["evaluator-2"]
    traces = [RequestTrace() for _ in range(CAPACITY)]
    outcomes: dict[int, object] = {}
    elapsed_s: dict[int, float] = {}

    def call(index: int) -> None:
        started = time.monotonic()
        try:
            outcomes[index] = client.request(
                "evaluator",
                "ping",
                m.PingRequest(delay_s=BURST_DELAY_S),
                timeout_s=BURST_TIMEOUT_S,
                trace=traces[index],
            )
        except Exception as error:  # recorded: the assertion below names it
            outcomes[index] = error
        elapsed_s[index] = time.monotonic() - started

    callers = [threading.Thread(target=call, args=(i,)) for i in range(CAPACITY)]
    for thread in callers:
        thread.start()
    # The client spreads the burst two and two (fewest in flight first).
    wait_for(lambda: sorted(queue_depths(client).values()) == [2, 2])
    two_evaluators.kill("evaluator-2", signal.SIGKILL)
    for thread in callers:
        thread.join(timeout=BURST_TIMEOUT_S + 5)
        assert not thread.is_alive()
    for index in range(CAPACITY):
        assert isinstance(outcomes[index], m.PingReply), outcomes[index]
        assert elapsed_s[index] < BURST_TIMEOUT_S
        assert traces[index].ok_replies() == 1  # answered exactly once
    # The two the killed instance held went silent and were answered by the other.
    moved = [t for t in traces if t.attempts[0] == (killed_id, "silent")]
    assert len(moved) == 2, [t.attempts for t in traces]
    assert all(t.attempts[1] == (ids["evaluator"], "ok") for t in moved)
    assert [s.instance_id for s in client.instances("evaluator")] == [ids["evaluator"]]


def test_a_restarted_instance_serves_again_and_down_stops_every_instance(
    two_evaluators: LocalStack, client: Client
) -> None:
    two_evaluators.start("evaluator-2")  # after the kill above: its own log, a new record
    healthy = two_evaluators.wait_healthy(60, services=["evaluator-2"])
    assert healthy["evaluator-2"].pid == two_evaluators.processes["evaluator-2"].pid
    wait_for(lambda: len(client.instances("evaluator")) == 2)
    processes = list(two_evaluators.processes.values())
    assert {p.name for p in processes} == {"router", "evaluator", "evaluator-2"}
    assert all(Path(p.log_path).name == f"{p.name}.log" for p in processes)
    stopped = two_evaluators.down()
    assert set(stopped) == {"router", "evaluator", "evaluator-2"}
    assert not any(p.alive() for p in processes)
