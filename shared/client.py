"""The typed client: `request(service, verb, message, timeout_s)` -> typed reply or typed error.

Several instances of a service may serve under one prefix, on one host or several. Each
declares a liveliness token `<prefix>/alive/<service>/<instance_id>` and every verb twice:
at the verb's key and at its instance key (`KeySpace.instance_verb`). The client shares
the requests out among them:

* Discovery: at its first request to a service, a liveliness get lists the instances
  alive; a liveliness subscriber then sees instances come and go (`InstancePool`).
* Choice: the instance with the fewest of this client's requests in flight; among those,
  the one sent to least recently (round robin). An instance that just answered `busy` or
  went silent is chosen after the others for a few seconds.
* Retries, within the request's one deadline (its `timeout_s`): a `busy` reply (refused
  at admission, before anything ran) and an attempt that ended without any reply (no
  queryable at the instance key: it is gone; or its link closed mid-request: it died) go
  to another instance not yet tried for this request. Each instance is tried once per
  request; when every known instance stayed silent, the caller gets `unavailable` at once.
  (Not the verb's key: just after an instance's link closed, the router may still route a
  query there, which then waits for its whole timeout.) A timeout is not retried: the
  request's time is spent.
* Exactly once: attempts are sequential. The next one is sent only after Zenoh has ended
  the previous one's query (its reply came, its instance's link closed, or nothing
  matched), so two instances never hold the same request, and no attempt follows a
  reply. The verbs of `NOT_RESENT_AFTER_LOSS` are not sent again after an attempt that
  ended without a reply (the instance may have stored or deleted before it died: a second
  `demos/add` would store the demo twice): the caller gets `unavailable`. Their `busy` is
  retried (nothing ran).
* Read verbs (`lensdff.shared.access.HTTP_READS`: health, demo listing and reading, text
  embedding, scene) go to the verb's key, the router choosing the instance: those keys are
  what the read-only TLS identity may query. A `busy` read is sent once more to every
  instance at once (`QueryTarget.ALL`) and the first ok reply is taken: a read changes
  nothing, so it may run on several instances. A read that went silent is sent once more
  the same way when liveliness shows more than one instance (else `unavailable` at once).
* No instance known (no token seen, e.g. liveliness not allowed): the verb's key, as with
  a single instance.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import random
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import Any, Literal

import pydantic_core
import zenoh
from lensdff.shared.access import HTTP_READS
from lensdff.shared.codec import decode, encode_for_send
from lensdff.shared.config import RuntimeSettings, runtime_settings
from lensdff.shared.errors import (
    ERROR_TYPES,
    BadRequestError,
    BusyError,
    InternalError,
    LensdffError,
    RequestTimeoutError,
    UnavailableError,
)
from lensdff.shared.keys import DEFAULT_PREFIX, KeySpace
from lensdff.shared.messages import ErrorReply, Health, Message
from lensdff.shared.session import open_session
from lensdff.shared.verbs import contract

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 10.0
# Zenoh ends a get with no reply at once when no queryable matches; a get that ran to
# (nearly) its timeout was heard but not answered.
_TIMED_OUT_FRACTION = 0.9
# A request's attachment (small JSON, see `RequestMeta`) is refused above this size.
MAX_ATTACHMENT_BYTES = 1024
# A call made while serving a request gets the caller's remaining time less a reserve to
# send its own reply: this fraction of what remains, within these bounds (seconds).
NESTED_RESERVE_FRACTION = 0.1
NESTED_RESERVE_BOUNDS_S = (0.05, 1.0)
# Verbs not sent to another instance after an attempt ended without a reply: the instance
# may have done the work before it went away, and doing it twice is not harmless
# (`demos/add` with a generated id would store the demo twice; a second `demos/delete`
# answers `not_found` for a demo it deleted). Every other verb computes, reads, or sets a
# value (a tally, tau) that a second attempt sets again to the same.
NOT_RESENT_AFTER_LOSS: frozenset[tuple[str, str]] = frozenset(
    {("distill", "demos/add"), ("distill", "demos/delete")}
)
# The first request to a service waits this long at most for the liveliness get that
# lists its instances (a router answers in milliseconds; a quarter of the request's
# timeout when that is less).
DISCOVERY_TIMEOUT_S = 1.0
# After `busy`, or an attempt that ended without a reply, an instance is chosen after
# the others for this long (seconds).
BUSY_AVOID_S = 1.0
SILENT_AVOID_S = 5.0

# How one attempt ended: an ok reply; `busy`; another typed error; no reply, the query
# ended early (nothing matched, or the replier's link closed); no reply by the timeout.
Outcome = Literal["ok", "busy", "error", "silent", "timeout"]

# Monotonic deadline (time.monotonic() seconds) of the request being served on this
# thread, set by the service runtime around each handler; None outside a request.
_DEADLINE: ContextVar[float | None] = ContextVar("lensdff_request_deadline", default=None)


@dataclass(frozen=True)
class RequestMeta:
    """What a request carries besides its payload, as its Zenoh attachment (UTF-8 JSON).

    timeout_s: how long the caller waits for the reply (relative, so host clocks may
        differ); a service refuses at once work it cannot finish within it, and stops
        waiting on its own downstream calls before it runs out.
    request_id: a caller-chosen id, echoed in the attachment of an ok reply.
    """

    timeout_s: float | None = None
    request_id: str | None = None

    def encode(self) -> bytes:
        fields = {"timeout_s": self.timeout_s, "request_id": self.request_id}
        return json.dumps({k: v for k, v in fields.items() if v is not None}).encode()

    @classmethod
    def parse(cls, raw: bytes | None) -> RequestMeta:
        """The attachment of a received query; BadRequestError if it is malformed."""
        if not raw:
            return cls()
        if len(raw) > MAX_ATTACHMENT_BYTES:
            raise BadRequestError(
                f"request attachment of {len(raw)} bytes exceeds {MAX_ATTACHMENT_BYTES} bytes"
            )
        try:
            body = pydantic_core.from_json(raw)
        except ValueError:
            raise BadRequestError(
                'request attachment must be UTF-8 JSON like {"timeout_s": 10}'
            ) from None
        if not isinstance(body, dict) or not set(body) <= {"timeout_s", "request_id"}:
            raise BadRequestError(
                'request attachment must be a JSON object with only "timeout_s", "request_id"'
            )
        timeout_s, request_id = body.get("timeout_s"), body.get("request_id")
        if timeout_s is not None and (
            isinstance(timeout_s, bool)
            or not isinstance(timeout_s, (int, float))
            or not math.isfinite(timeout_s)
            or timeout_s <= 0
        ):
            raise BadRequestError(
                f"request attachment timeout_s must be a positive number, got {timeout_s!r}"
            )
        if request_id is not None and (not isinstance(request_id, str) or len(request_id) > 64):
            raise BadRequestError("request attachment request_id must be a string of <= 64 chars")
        return cls(None if timeout_s is None else float(timeout_s), request_id)


@contextmanager
def deadline_scope(deadline: float | None) -> Iterator[None]:
    """Calls from this thread inside the block finish before `deadline` (monotonic s)."""
    token = _DEADLINE.set(deadline)
    try:
        yield
    finally:
        _DEADLINE.reset(token)


def budgeted_timeout(timeout_s: float, service: str, verb: str) -> float:
    """`timeout_s`, shortened to fit the budget of the request being served (if any)."""
    deadline = _DEADLINE.get()
    if deadline is None:
        return timeout_s
    remaining = deadline - time.monotonic()
    low, high = NESTED_RESERVE_BOUNDS_S
    budget = remaining - min(high, max(low, NESTED_RESERVE_FRACTION * remaining))
    if budget <= 0:
        raise RequestTimeoutError(
            f"no time left for {service}/{verb}: the caller's timeout is (nearly) spent",
            service=service,
            verb=verb,
        )
    return min(timeout_s, budget)


def is_read(service: str, verb: str) -> bool:
    """Whether `verb` only reads (`HTTP_READS`): sent on the verb's key, see the module."""
    return verb in HTTP_READS["*"] or verb in HTTP_READS.get(service, frozenset())


@dataclass
class InstanceStats:
    """One instance of a service as this client sees it; the counts are this client's."""

    instance_id: str
    in_flight: int = 0  # requests of this client at it now
    sent: int = 0  # attempts sent to it
    answered: int = 0  # ok replies it sent
    busy: int = 0  # `busy` replies
    silent: int = 0  # attempts that ended without a reply
    last_sent: float = 0.0  # order of the last choice (round robin among equals)
    avoid_until: float = 0.0  # monotonic time until which it is chosen after the others


class InstancePool:
    """The live instances of one service, from their liveliness tokens (thread-safe).

    A liveliness subscriber (declared first, so no change is missed) keeps the set; a
    liveliness get fills it at once. A get reply for an instance whose token the
    subscriber already saw go is ignored (the reply was older); the subscriber's own
    announcement brings an instance back (its session re-declares the token when it
    reconnects, after a router restart, with the same id).
    """

    def __init__(
        self, session: zenoh.Session, keys: KeySpace, service: str, timeout_s: float
    ) -> None:
        self.service = service
        self._keys = keys
        self._lock = threading.Lock()
        self._live: dict[str, InstanceStats] = {}
        self._gone: set[str] = set()
        self._order = itertools.count(1)
        selector = keys.liveliness_all(service)
        liveliness = session.liveliness()
        self._subscriber = liveliness.declare_subscriber(selector, self._on_sample)
        for reply in liveliness.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                self._seen(str(reply.ok.key_expr), alive=True, listed=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # on Zenoh's thread: quick
        self._seen(str(sample.key_expr), alive=sample.kind == zenoh.SampleKind.PUT)

    def _seen(self, key: str, *, alive: bool, listed: bool = False) -> None:
        parsed = self._keys.parse_liveliness(key)
        if parsed is None or parsed[0] != self.service:
            return
        instance_id = parsed[1]
        with self._lock:
            if not alive:
                self._gone.add(instance_id)
                self._live.pop(instance_id, None)
                return
            if listed and instance_id in self._gone:
                return
            self._gone.discard(instance_id)
            if instance_id not in self._live:
                # A random place in the round robin, so clients do not all start on one;
                # before every instance chosen so far, so a new instance is chosen next.
                self._live[instance_id] = InstanceStats(instance_id, last_sent=-random.random())

    def choose(self, exclude: set[str]) -> InstanceStats | None:
        """The instance to send to next (counted in flight until `finish`), or None when
        every live one is in `exclude`."""
        with self._lock:
            now = time.monotonic()
            candidates = [s for i, s in self._live.items() if i not in exclude]
            if not candidates:
                return None
            chosen = min(candidates, key=lambda s: (s.avoid_until > now, s.in_flight, s.last_sent))
            chosen.in_flight += 1
            chosen.sent += 1
            chosen.last_sent = next(self._order)
            return chosen

    def finish(self, instance: InstanceStats, outcome: Outcome) -> None:
        with self._lock:
            instance.in_flight -= 1
            now = time.monotonic()
            if outcome == "ok":
                instance.answered += 1
            elif outcome == "busy":
                instance.busy += 1
                instance.avoid_until = now + BUSY_AVOID_S
            elif outcome == "silent":
                instance.silent += 1
                instance.avoid_until = now + SILENT_AVOID_S

    def snapshot(self) -> list[InstanceStats]:
        """Copies of the live instances' stats, by id."""
        with self._lock:
            return [replace(self._live[i]) for i in sorted(self._live)]

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:  # the session is closed already
            pass


@dataclass
class RequestTrace:
    """What one request did, for callers that count (the load benchmark, tests): pass one
    to `Client.request`. `attempts`: (instance id, None for the verb's key; outcome)."""

    request_id: str = ""
    attempts: list[tuple[str | None, Outcome]] = field(default_factory=list)
    ok_read: int = 0  # ok replies the client read
    err_read: int = 0  # error replies the client read (typed, or Zenoh's own)
    _handlers: list[Any] = field(default_factory=list, repr=False)

    def ok_replies(self) -> int:
        """Every ok reply Zenoh delivered for this request: those the client read and any
        that came after, on any attempt. Waits until each attempt's query has ended (its
        repliers finished it, or its timeout passed)."""
        for handler in self._handlers:
            self.ok_read += sum(1 for reply in handler if reply.ok is not None)
        self._handlers.clear()
        return self.ok_read

    @property
    def instance_id(self) -> str | None:
        """The instance that answered ok (None: none did, or the verb's key did)."""
        for instance_id, outcome in self.attempts:
            if outcome == "ok":
                return instance_id
        return None


class Client:
    """Talks to LensDFF services over one Zenoh session (thread-safe)."""

    def __init__(
        self, session: zenoh.Session, prefix: str = DEFAULT_PREFIX, *, owns_session: bool = False
    ) -> None:
        self.session = session
        self.keys = KeySpace(prefix)
        self._owns_session = owns_session
        self._pools: dict[tuple[str, str], InstancePool] = {}
        self._pools_lock = threading.Lock()

    @classmethod
    def connect(cls, settings: RuntimeSettings | None = None) -> Client:
        """Open a session from settings (default: LENSDFF_* environment variables)."""
        settings = settings or runtime_settings()
        return cls(open_session(settings.zenoh), settings.prefix, owns_session=True)

    def close(self) -> None:
        with self._pools_lock:
            pools, self._pools = list(self._pools.values()), {}
        for pool in pools:
            pool.close()
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        _type: type[BaseException] | None,
        _value: BaseException | None,
        _traceback: TracebackType | None,
    ) -> None:
        self.close()

    # ---- instances ----------------------------------------------------------------
    def pool(self, service: str, timeout_s: float = DISCOVERY_TIMEOUT_S) -> InstancePool:
        """The instances of `service` under this client's prefix (discovered at first use,
        waiting up to `timeout_s` for the liveliness get)."""
        contract(service, "health")  # an unknown service: KeyError naming the services
        pool_key = (self.keys.prefix, service)
        with self._pools_lock:
            pool = self._pools.get(pool_key)
            if pool is None:
                pool = InstancePool(self.session, self.keys, service, timeout_s)
                self._pools[pool_key] = pool
            return pool

    def instances(self, service: str) -> list[InstanceStats]:
        """The live instances of `service` with this client's counts, by id."""
        return self.pool(service).snapshot()

    def health_all(self, service: str, timeout_s: float = 3.0) -> list[tuple[Health, float]]:
        """(health, round trip in s) of every instance of `service` that answers within
        `timeout_s`, by instance id: one query to the health key, to all of them."""
        started = time.monotonic()
        replies = self.session.get(
            self.keys.verb(service, "health"),
            payload=b"{}",
            timeout=timeout_s,
            attachment=RequestMeta(timeout_s).encode(),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        found: dict[str, tuple[Health, float]] = {}
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                health = decode(reply.ok.payload.to_bytes(), Health)
            except BadRequestError:
                continue  # not a health reply this client reads: listed as silent
            found[health.instance_id] = (health, time.monotonic() - started)
        return [found[i] for i in sorted(found)]

    # ---- requests -----------------------------------------------------------------
    def request(
        self,
        service: str,
        verb: str,
        message: Message | None = None,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        trace: RequestTrace | None = None,
    ) -> Message:
        """Send `message` (default: the verb's empty request) and return the typed reply."""
        verb_contract = contract(service, verb)
        message = message if message is not None else verb_contract.request()
        if not isinstance(message, verb_contract.request):
            raise TypeError(
                f"{service}/{verb} takes a {verb_contract.request.__name__}, "
                f"not a {type(message).__name__}"
            )
        payload, encoding = encode_for_send(message)
        return self.request_bytes(
            service, verb, payload, encoding=encoding, timeout_s=timeout_s, trace=trace
        )

    def request_bytes(
        self,
        service: str,
        verb: str,
        payload: bytes | bytearray,
        *,
        encoding: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        trace: RequestTrace | None = None,
    ) -> Message:
        """Send an already-encoded payload (diagnostics, tests, other encoders).

        Called while serving a request (a service calling another), the timeout is cut
        to what remains of that request's budget, so the caller hears why in time.
        """
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a positive number of seconds, not {timeout_s!r}")
        verb_contract = contract(service, verb)
        timeout_s = budgeted_timeout(float(timeout_s), service, verb)
        call = _Call(self, service, verb, verb_contract.reply, payload, encoding, timeout_s, trace)
        return call.read() if is_read(service, verb) else call.shared()


class _Call:
    """One request: its attempts, one at a time, within one deadline (see the module)."""

    def __init__(
        self,
        client: Client,
        service: str,
        verb: str,
        reply_type: type[Message],
        payload: bytes | bytearray,
        encoding: str | None,
        timeout_s: float,
        trace: RequestTrace | None,
    ) -> None:
        self.client, self.service, self.verb = client, service, verb
        self.reply_type, self.payload, self.encoding = reply_type, payload, encoding
        self.timeout_s = timeout_s
        self.deadline = time.monotonic() + timeout_s
        self.trace = trace
        # One id for every attempt (echoed in the ok reply).
        self.request_id = (trace.request_id if trace is not None else "") or uuid.uuid4().hex
        if trace is not None:
            trace.request_id = self.request_id
        self.verb_key = client.keys.verb(service, verb)

    def remaining_s(self) -> float:
        return self.deadline - time.monotonic()

    def shared(self) -> Message:
        """A verb that does work: to one instance at a time, retried on another."""
        discovery_s = min(DISCOVERY_TIMEOUT_S, max(0.05, self.remaining_s() / 4))
        pool = self.client.pool(self.service, discovery_s)
        tried: set[str] = set()
        refused: LensdffError | None = None  # the last `busy`
        while True:
            remaining = self.remaining_s()
            if remaining <= 0:
                raise refused or _timeout(self.service, self.verb, self.timeout_s)
            instance = pool.choose(tried)
            if instance is None:
                if refused is not None:
                    raise refused  # every instance that answered refused it
                if tried:  # each known instance stayed silent
                    raise self.unavailable(self.verb_key)
                # No instance known: the verb's key, as a single instance is reached.
                return self.final(self.verb_key, remaining)
            tried.add(instance.instance_id)
            key = self.client.keys.instance_verb(self.service, instance.instance_id, self.verb)
            outcome: Outcome = "error"
            try:
                outcome, reply, error = self.attempt(instance.instance_id, key, remaining)
            finally:
                pool.finish(instance, outcome)
            if reply is not None:
                return reply
            if outcome == "busy":
                refused = error
                log.debug("%s/%s: %s is busy; trying another", self.service, self.verb, key)
                continue
            if outcome == "silent":
                if (self.service, self.verb) in NOT_RESENT_AFTER_LOSS:
                    raise UnavailableError(
                        f"no {self.service} service answered at {key!r}: the instance went "
                        "away during the request, which may or may not have been done, so it "
                        f"is not sent again (a second {self.verb} would not be harmless); "
                        "check, then send it again if need be",
                        service=self.service,
                        verb=self.verb,
                    )
                log.info("%s/%s: %s gave no reply; trying another", self.service, self.verb, key)
                continue
            assert error is not None
            raise error

    def read(self) -> Message:
        """A read verb: the verb's key; a `busy` one again to every instance at once, a
        silent one too when another instance is alive."""
        outcome, reply, error = self.attempt(None, self.verb_key, self.timeout_s)
        if reply is not None:
            return reply
        remaining = self.remaining_s()
        if remaining > 0 and (
            outcome == "busy"
            or (outcome == "silent" and len(self.client.instances(self.service)) > 1)
        ):
            return self.final(self.verb_key, remaining, zenoh.QueryTarget.ALL)
        raise error or self.unavailable(self.verb_key)

    def final(
        self,
        key: str,
        timeout_s: float,
        target: zenoh.QueryTarget = zenoh.QueryTarget.BEST_MATCHING,
    ) -> Message:
        """The last attempt, on the verb's key: its reply, or its error raised."""
        _outcome, reply, error = self.attempt(None, key, timeout_s, target)
        if reply is not None:
            return reply
        raise error or self.unavailable(key)

    def unavailable(self, key: str) -> UnavailableError:
        return UnavailableError(
            f"no {self.service} service answered at {key!r}: is it running and on the same "
            f"router and prefix ({self.client.keys.prefix!r})? `lensdff health` lists what is up",
            service=self.service,
            verb=self.verb,
        )

    def attempt(
        self,
        instance_id: str | None,
        key: str,
        timeout_s: float,
        target: zenoh.QueryTarget = zenoh.QueryTarget.BEST_MATCHING,
    ) -> tuple[Outcome, Message | None, LensdffError | None]:
        """Send once to `key`: (how it ended, the decoded ok reply, the typed error).

        Consolidation NONE: Zenoh delivers every reply (with target ALL, the first ok one
        is taken); the query ends once its repliers have finished it or its timeout passed.
        """
        started = time.monotonic()
        replies = self.client.session.get(
            key,
            payload=self.payload,
            encoding=self.encoding,
            timeout=timeout_s,
            attachment=RequestMeta(timeout_s, self.request_id).encode(),
            target=target,
            consolidation=zenoh.ConsolidationMode.NONE,
            # Block rather than drop a large request (the services reply with BLOCK too).
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        if self.trace is not None:
            self.trace._handlers.append(replies)
        kept: tuple[Outcome, LensdffError] | None = None
        for reply in replies:
            if reply.ok is not None:
                if self.trace is not None:
                    self.trace.ok_read += 1
                try:
                    message = decode(reply.ok.payload.to_bytes(), self.reply_type)
                except BadRequestError as error:
                    unreadable = InternalError(
                        f"{self.service}/{self.verb} sent a reply this client cannot read: "
                        f"{error.message} (version mismatch between client and service?)",
                        service=self.service,
                        verb=self.verb,
                    )
                    kept = kept or ("error", unreadable)
                else:
                    return self.noted(instance_id, "ok"), message, None
            else:
                assert reply.err is not None
                if self.trace is not None:
                    self.trace.err_read += 1
                failure = _error_from_reply(
                    reply.err.payload.to_bytes(), self.service, self.verb, timeout_s
                )
                kind: Outcome = "error"
                if isinstance(failure, BusyError):
                    kind = "busy"
                elif isinstance(failure, RequestTimeoutError):
                    kind = "timeout"
                # With target ALL, a `busy` is kept only while no other error came.
                if kept is None or (kept[0] == "busy" and kind != "busy"):
                    kept = (kind, failure)
            if target != zenoh.QueryTarget.ALL:
                break
        if kept is not None:
            return self.noted(instance_id, kept[0]), None, kept[1]
        if time.monotonic() - started >= _TIMED_OUT_FRACTION * timeout_s:
            late = _timeout(self.service, self.verb, timeout_s)
            return self.noted(instance_id, "timeout"), None, late
        return self.noted(instance_id, "silent"), None, None

    def noted(self, instance_id: str | None, outcome: Outcome) -> Outcome:
        if self.trace is not None:
            self.trace.attempts.append((instance_id, outcome))
        return outcome


def _timeout(service: str, verb: str, timeout_s: float) -> RequestTimeoutError:
    return RequestTimeoutError(
        f"{service}/{verb} gave no answer within {timeout_s:g} s", service=service, verb=verb
    )


def _error_from_reply(payload: bytes, service: str, verb: str, timeout_s: float) -> LensdffError:
    try:
        body = json.loads(payload)
        error = ErrorReply.model_validate(body)
    except (ValueError, TypeError):
        # Not one of ours: Zenoh itself reports a query that ran out of time as b"Timeout".
        text = payload.decode("utf-8", "replace")
        if text.strip().lower() == "timeout":
            return _timeout(service, verb, timeout_s)
        return InternalError(f"unrecognised error reply: {text[:200]}", service=service, verb=verb)
    error_type = ERROR_TYPES.get(error.code, InternalError)
    return error_type(error.message, service=error.service, verb=error.verb, details=error.details)
