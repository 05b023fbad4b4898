"""The client's load sharing over a scripted Zenoh session: which instance each attempt goes
to, what is retried and what is not (the live behaviour: tests/integration/
test_instances_live.py)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import zenoh
from lensdff.shared import messages as m
from lensdff.shared.client import (
    NOT_RESENT_AFTER_LOSS,
    Client,
    InstancePool,
    RequestTrace,
    is_read,
)
from lensdff.shared.codec import encode
from lensdff.shared.errors import BusyError, RequestTimeoutError, UnavailableError
from lensdff.shared.keys import KeySpace
from lensdff.shared.runtime import error_payload
from lensdff.shared.verbs import contracts

PREFIX = "site1/robot2"
KEYS = KeySpace(PREFIX)


@dataclass
class _Bytes:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    key_expr: str
    kind: zenoh.SampleKind = field(default_factory=lambda: zenoh.SampleKind.PUT)
    payload: _Bytes = field(default_factory=lambda: _Bytes(b""))
    attachment: None = None


@dataclass
class _Reply:
    ok: _Sample | None = None
    err: _Sample | None = None


def ok(service: str = "evaluator") -> list[_Reply]:
    body, _encoding = encode(m.PingReply(service=service, payload=np.arange(3, dtype=np.uint8)))
    return [_Reply(ok=_Sample("", payload=_Bytes(body)))]


def busy() -> list[_Reply]:
    error = BusyError("at capacity", service="evaluator", verb="ping")
    return [_Reply(err=_Sample("", payload=_Bytes(error_payload(error))))]


SILENT: list[_Reply] = []  # the query ended with no reply: nothing matched, or the link closed


class _Liveliness:
    def __init__(self, session: FakeSession) -> None:
        self.session = session

    def declare_subscriber(self, selector: str, callback: Callable[[Any], None]) -> Any:
        self.session.subscribers.append(callback)

        class Subscriber:
            def undeclare(self) -> None:
                pass

        return Subscriber()

    def get(self, selector: str, timeout: float) -> Iterator[_Reply]:
        service = self.session.service
        return iter([_Reply(ok=_Sample(KEYS.liveliness(service, i))) for i in self.session.alive])


class FakeSession:
    """Answers each get from `script`: key -> a list of reply lists, one per get; the
    instances of `service` in `alive` have liveliness tokens."""

    def __init__(
        self, alive: list[str], script: dict[str, list[list[_Reply]]], service: str = "evaluator"
    ) -> None:
        self.alive = alive
        self.service = service
        self.script = script
        self.sent: list[tuple[str, Any]] = []
        self.subscribers: list[Callable[[Any], None]] = []

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self)

    def get(self, key: str, **options: Any) -> Iterator[_Reply]:
        self.sent.append((key, options.get("target")))
        answers = self.script.get(key)
        return iter(answers.pop(0) if answers else [])  # a channel: read once

    def token(self, instance_id: str, kind: zenoh.SampleKind) -> None:
        for callback in self.subscribers:
            callback(_Sample(KEYS.liveliness("evaluator", instance_id), kind))


def instance_key(instance_id: str, verb: str = "ping", service: str = "evaluator") -> str:
    return KEYS.instance_verb(service, instance_id, verb)


def client_of(session: FakeSession) -> Client:
    return Client(session, PREFIX)  # type: ignore[arg-type]


def ping(client: Client, trace: RequestTrace, timeout_s: float = 5.0) -> m.Message:
    return client.request("evaluator", "ping", m.PingRequest(), timeout_s=timeout_s, trace=trace)


def test_instance_keys_and_liveliness_keys() -> None:
    assert KEYS.instance_verb("distill", "ab12", "demos/add") == (
        "site1/robot2/distill/instance/ab12/demos/add"
    )
    assert KEYS.parse_liveliness("site1/robot2/alive/planner/ab12") == ("planner", "ab12")
    for other in ("lensdff/alive/planner/ab12", "site1/robot2/alive/planner", "x"):
        assert KEYS.parse_liveliness(other) is None
    with pytest.raises(ValueError, match="may not begin with 'instance'"):
        KEYS.verb("planner", "instance/x")
    with pytest.raises(ValueError, match="not a valid key part"):
        KEYS.instance_verb("planner", "a*", "grasp")
    for service in ("perception", "distill", "planner", "evaluator"):
        assert not any(verb.split("/")[0] == "instance" for verb in contracts(service))


def test_the_reads_are_the_http_reads_and_adds_are_not_resent() -> None:
    assert is_read("planner", "health") and is_read("distill", "demos/get")
    assert is_read("evaluator", "scene") and not is_read("evaluator", "evaluate")
    assert not is_read("distill", "demos/add") and not is_read("planner", "ping")
    assert ("distill", "demos/add") in NOT_RESENT_AFTER_LOSS


def test_requests_go_round_robin_to_each_instance_by_its_own_key() -> None:
    session = FakeSession(["aaa", "bbb"], {instance_key(i): [ok()] * 3 for i in ("aaa", "bbb")})
    client = client_of(session)
    answered = []
    for _ in range(4):
        trace = RequestTrace()
        assert isinstance(ping(client, trace), m.PingReply)
        answered.append(trace.instance_id)
    assert sorted(answered) == ["aaa", "aaa", "bbb", "bbb"]
    assert answered[0] != answered[1] and answered[2] != answered[3]
    assert {key for key, _ in session.sent} == {instance_key("aaa"), instance_key("bbb")}
    assert [s.answered for s in client.instances("evaluator")] == [2, 2]


def test_the_instance_with_fewer_requests_in_flight_is_chosen() -> None:
    pool = InstancePool(FakeSession(["aaa", "bbb"], {}), KEYS, "evaluator", 1.0)  # type: ignore[arg-type]
    first = pool.choose(set())
    second = pool.choose(set())
    assert first is not None and second is not None and first.instance_id != second.instance_id
    pool.finish(second, "ok")
    again = pool.choose(set())  # `first` still has one in flight
    assert again is not None and again.instance_id == second.instance_id
    assert pool.choose({"aaa", "bbb"}) is None


def test_busy_is_retried_on_another_instance_once_each() -> None:
    session = FakeSession(
        ["aaa", "bbb"], {instance_key("aaa"): [busy(), busy()], instance_key("bbb"): [ok()]}
    )
    client = client_of(session)
    trace = RequestTrace()
    pool = client.pool("evaluator")
    while (chosen := pool.choose(set())) and chosen.instance_id != "bbb":
        pool.finish(chosen, "ok")  # turn the round robin so that "aaa" is next
    assert chosen is not None
    pool.finish(chosen, "ok")
    assert isinstance(ping(client, trace), m.PingReply)
    assert trace.attempts == [("aaa", "busy"), ("bbb", "ok")]
    # Both busy: the caller hears `busy` after one attempt on each, at once.
    session.script = {instance_key("aaa"): [busy()], instance_key("bbb"): [busy()]}
    trace = RequestTrace()
    with pytest.raises(BusyError):
        ping(client, trace)
    assert sorted(i for i, _ in trace.attempts) == ["aaa", "bbb"]
    assert {o for _, o in trace.attempts} == {"busy"}


def test_a_silent_instance_is_skipped_and_all_silent_is_unavailable_at_once() -> None:
    session = FakeSession(["aaa", "bbb"], {instance_key("bbb"): [ok()]})
    client = client_of(session)
    trace = RequestTrace()
    ping(client, trace)
    assert trace.attempts[-1] == ("bbb", "ok") and set(trace.attempts) <= {
        ("aaa", "silent"),
        ("bbb", "ok"),
    }
    # Nobody answers: each instance once, then `unavailable` (not the verb's key, which
    # the router may still route to an instance whose link just closed).
    session.script = {}
    trace = RequestTrace()
    with pytest.raises(UnavailableError, match="no evaluator service answered"):
        ping(client, trace)
    assert sorted(str(i) for i, _ in trace.attempts) == ["aaa", "bbb"]
    assert KEYS.verb("evaluator", "ping") not in {key for key, _ in session.sent}


def test_a_demo_add_is_not_sent_again_after_its_instance_went_silent() -> None:
    session = FakeSession(["aaa", "bbb"], {}, service="distill")
    client = client_of(session)
    trace = RequestTrace()
    with pytest.raises(UnavailableError, match="not sent again"):
        client.request_bytes("distill", "demos/add", b"{}", timeout_s=5, trace=trace)
    assert len(trace.attempts) == 1 and trace.attempts[0][1] == "silent"
    assert len(session.sent) == 1


def test_instances_come_and_go_with_their_tokens() -> None:
    session = FakeSession(["aaa"], {})
    client = client_of(session)
    pool = client.pool("evaluator")
    assert [s.instance_id for s in client.instances("evaluator")] == ["aaa"]
    session.token("bbb", zenoh.SampleKind.PUT)
    assert [s.instance_id for s in client.instances("evaluator")] == ["aaa", "bbb"]
    session.token("aaa", zenoh.SampleKind.DELETE)
    # A liveliness get's reply older than the subscriber's news does not revive it ...
    pool._seen(KEYS.liveliness("evaluator", "aaa"), alive=True, listed=True)
    assert [s.instance_id for s in client.instances("evaluator")] == ["bbb"]
    # ... its token declared again does (its session reconnected after a router restart).
    session.token("aaa", zenoh.SampleKind.PUT)
    assert [s.instance_id for s in client.instances("evaluator")] == ["aaa", "bbb"]


def test_no_instance_known_uses_the_verbs_key_and_reads_always_do() -> None:
    session = FakeSession([], {KEYS.verb("evaluator", "ping"): [ok()]})
    client = client_of(session)
    trace = RequestTrace()
    assert isinstance(ping(client, trace), m.PingReply)
    assert trace.attempts == [(None, "ok")]
    health = m.Health(
        service="evaluator",
        instance_id="aaa",
        version="0",
        status="ok",
        uptime_s=1.0,
        pid=1,
        prefix=PREFIX,
        verbs=["health"],
        backends={},
        workers=1,
        queue_depth=0,
        queue_capacity=1,
    )
    body = health.model_dump_json().encode()
    session.alive = ["aaa", "bbb"]
    session.script = {
        KEYS.verb("evaluator", "health"): [[_Reply(ok=_Sample("", payload=_Bytes(body)))]]
    }
    assert client.request("evaluator", "health").instance_id == "aaa"  # type: ignore[attr-defined]
    assert session.sent[-1] == (KEYS.verb("evaluator", "health"), zenoh.QueryTarget.BEST_MATCHING)


def test_a_busy_read_is_sent_once_more_to_every_instance() -> None:
    # `scene` is a read: `busy` from the router's choice, then one query to all of them
    # (both refuse here), on the verb's key only.
    scene_key = KEYS.verb("evaluator", "scene")
    session = FakeSession(["aaa", "bbb"], {scene_key: [busy(), busy() + busy()]})
    client = client_of(session)
    trace = RequestTrace()
    with pytest.raises(BusyError):
        client.request_bytes("evaluator", "scene", b"{}", timeout_s=5, trace=trace)
    assert session.sent == [
        (scene_key, zenoh.QueryTarget.BEST_MATCHING),
        (scene_key, zenoh.QueryTarget.ALL),
    ]
    assert trace.attempts == [(None, "busy"), (None, "busy")] and trace.err_read == 3


def test_a_silent_read_goes_once_to_all_when_another_instance_is_alive() -> None:
    key = KEYS.verb("evaluator", "scene")
    session = FakeSession(["aaa"], {})
    client = client_of(session)
    with pytest.raises(UnavailableError, match="no evaluator service answered"):
        client.request_bytes("evaluator", "scene", b"{}", timeout_s=5)
    assert session.sent == [(key, zenoh.QueryTarget.BEST_MATCHING)]  # the only one: gone
    session.token("bbb", zenoh.SampleKind.PUT)
    session.sent.clear()
    with pytest.raises(UnavailableError):
        client.request_bytes("evaluator", "scene", b"{}", timeout_s=5)
    assert session.sent == [(key, zenoh.QueryTarget.BEST_MATCHING), (key, zenoh.QueryTarget.ALL)]


def test_a_timeout_is_not_retried() -> None:
    class Slow(FakeSession):
        def get(self, key: str, **options: Any) -> Iterator[_Reply]:
            self.sent.append((key, options.get("target")))
            time.sleep(options["timeout"])  # heard, never answered
            return iter([])

    session = Slow(["aaa", "bbb"], {})
    client = client_of(session)
    trace = RequestTrace()
    with pytest.raises(RequestTimeoutError):
        ping(client, trace, timeout_s=0.2)
    assert len(trace.attempts) == 1 and trace.attempts[0][1] == "timeout"
