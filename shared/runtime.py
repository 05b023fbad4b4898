"""The service runtime every LensDFF service is built on.

A `Service` opens a Zenoh session (retrying until the router is up), declares two
queryables per verb, at `<prefix>/<service>/<verb>` and at its instance key
`<prefix>/<service>/instance/<instance_id>/<verb>` (where clients that share load among
instances address it, `lensdff.shared.client`), and a liveliness token
`<prefix>/alive/<service>/<instance_id>`, and answers:

* Zenoh's callback thread only admits a query: it checks the attachment (`RequestMeta`)
  and the payload's size against the verb's limit (an oversize request is a
  `bad_request` at once: it never takes a queue slot or a worker), then hands it to a
  bounded worker pool, or refuses it at once with a typed `busy` error when the queue is
  full (never blocked), or when its deadline would pass before the work queued ahead of
  it and its own (estimated from the verb's recent service times) is done.
* Every request has a deadline: the caller's `timeout_s`, else the verb's
  `default_timeout_s` (`shared/verbs.py`). A request still queued at its deadline is
  answered `timeout` without running (nobody waits for it any more).
* Handlers run inside that deadline: `lensdff.shared.deadline` holds it, so a long
  handler stops with the typed `timeout` between trials or iterations
  (`check_deadline()`), and their own calls to other services are cut to it
  (`deadline_scope`), so a slow dependency is reported before the caller gives up.
* A worker decodes with the wire codec, checks the request's cost against the verb's
  caps (`check_cost`), calls the handler, and replies; every failure becomes a typed
  error sent with `reply_err`. Each query is always finished (`with query:`), so no
  caller waits for its timeout.
* SIGTERM/SIGINT stop admitting work, give in-flight requests `shutdown_grace_s`, then
  close the session.

Zenoh does not tell a queryable that its querier has gone (zenoh-python 1.x's `Query`
has no such signal; a querier's cancellation only drops its own reply callback), so the
deadline is what frees a worker whose caller has left.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, ClassVar

import zenoh
from lensdff.shared import __version__
from lensdff.shared import deadline as request_deadline
from lensdff.shared.access import check_http_access
from lensdff.shared.client import Client, RequestMeta, deadline_scope
from lensdff.shared.codec import ENCODING_JSON, decode, encode_for_send
from lensdff.shared.config import RuntimeSettings, add_runtime_arguments, runtime_settings
from lensdff.shared.errors import (
    BadRequestError,
    BusyError,
    InternalError,
    LensdffError,
    RequestTimeoutError,
)
from lensdff.shared.keys import KeySpace
from lensdff.shared.messages import ErrorReply, Health, HealthRequest, PingReply, PingRequest
from lensdff.shared.session import open_session
from lensdff.shared.verbs import PING_DELAY_CAP_S, VerbContract, check_cost, contract

log = logging.getLogger(__name__)

Handler = Callable[[Any], Any]

# Weight of the newest service time in each verb's running estimate (exponential mean).
SERVICE_TIME_SMOOTHING = 0.3


@dataclass
class _Admitted:
    """A request admitted to the worker pool (under `Service._in_flight_changed`)."""

    verb: str
    estimate_s: float  # expected handler time when admitted
    deadline: float  # monotonic time it must be answered by (caller's timeout or default)
    timeout_s: float  # that deadline, relative to arrival
    caller_timeout: bool  # whether the caller named it (else the verb's default)
    admitted: float  # monotonic time it was admitted
    started: float | None = None  # monotonic time a worker took it

    def remaining_work_s(self, now: float) -> float:
        if self.started is None:
            return self.estimate_s
        return max(0.0, self.estimate_s - (now - self.started))


def error_payload(error: LensdffError) -> bytes:
    reply = ErrorReply(
        code=error.code,  # type: ignore[arg-type]
        message=error.message,
        service=error.service,
        verb=error.verb,
        details=error.details,
    )
    return reply.model_dump_json().encode()


class Service:
    """Base of the four services: subclasses set `name` and `serve()` their verbs."""

    name: ClassVar[str]

    def __init__(self, settings: RuntimeSettings) -> None:
        self.settings = settings
        self.keys = KeySpace(settings.prefix)
        self.instance_id = uuid.uuid4().hex[:12]
        self._handlers: dict[str, tuple[VerbContract, Handler]] = {}
        self._started = time.monotonic()
        self._capacity = settings.workers + settings.queue_size
        self._in_flight = 0
        self._admitted: dict[int, _Admitted] = {}
        self._tickets = itertools.count()
        self._service_time_s: dict[str, float] = {}  # verb -> smoothed handler time
        self._in_flight_changed = threading.Condition()
        self._stop = threading.Event()
        self._executor: ThreadPoolExecutor | None = None
        self._client: Client | None = None
        self.serve("health", self._health)
        self.serve("ping", self._ping)

    @classmethod
    def from_args(cls, settings: RuntimeSettings, args: argparse.Namespace) -> Service:
        """Build from parsed flags; services with flags of their own override this."""
        return cls(settings)

    # ---- what subclasses use ------------------------------------------------------
    def serve(self, verb: str, handler: Handler) -> None:
        """Answer `verb` (its contract is in verbs.py) with `handler(request) -> reply`."""
        self._handlers[verb] = (contract(self.name, verb), handler)

    def backends(self) -> dict[str, str]:
        """Backend names for health (e.g. the vision-language model in use)."""
        return {}

    @property
    def client(self) -> Client:
        """A client on this service's own session, for calls to other services."""
        if self._client is None:
            raise RuntimeError(f"{self.name} is not running: no session to call other services")
        return self._client

    @property
    def stopping(self) -> threading.Event:
        return self._stop

    # ---- lifecycle ----------------------------------------------------------------
    def request_stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        """Serve until SIGTERM/SIGINT (or `request_stop()`)."""
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT):
                signal.signal(signum, lambda *_: self._stop.set())
        try:
            session = open_session(self.settings.zenoh, stop=self._stop)
        except LensdffError:
            if self._stop.is_set():
                return
            raise
        self._client = Client(session, self.settings.prefix)
        self._executor = ThreadPoolExecutor(
            self.settings.workers, thread_name_prefix=f"{self.name}-worker"
        )
        declared: list[Any] = []
        try:
            for verb, (verb_contract, handler) in self._handlers.items():
                # The verb's key (any instance: HTTP, bare gets, read verbs) and this
                # instance's own, where the client sends the work it shares out; each
                # reply carries the key its query was sent to.
                for key in (
                    self.keys.verb(self.name, verb),
                    self.keys.instance_verb(self.name, self.instance_id, verb),
                ):
                    declared.append(
                        session.declare_queryable(
                            key, self._admitter(key, verb_contract, handler), complete=True
                        )
                    )
            declared.append(
                session.liveliness().declare_token(
                    self.keys.liveliness(self.name, self.instance_id)
                )
            )
            log.info(
                "%s %s serving %s under %s/%s (workers=%d, queue=%d)",
                self.name,
                self.instance_id,
                ", ".join(sorted(self._handlers)),
                self.settings.prefix,
                self.name,
                self.settings.workers,
                self.settings.queue_size,
            )
            self._stop.wait()
            log.info("%s stopping", self.name)
        finally:
            for entity in reversed(declared):
                entity.undeclare()
            self._drain(self.settings.shutdown_grace_s)
            self._executor.shutdown(wait=False, cancel_futures=True)
            session.close()
            log.info("%s stopped", self.name)

    def _drain(self, grace_s: float) -> None:
        deadline = time.monotonic() + grace_s
        with self._in_flight_changed:
            while self._in_flight and time.monotonic() < deadline:
                self._in_flight_changed.wait(timeout=max(0.0, deadline - time.monotonic()))
            if self._in_flight:
                log.warning("%d requests still in flight at shutdown", self._in_flight)

    # ---- the query path -------------------------------------------------------------
    def _admitter(
        self, key: str, verb_contract: VerbContract, handler: Handler
    ) -> Callable[[zenoh.Query], None]:
        def admit(query: zenoh.Query) -> None:  # runs on Zenoh's thread: must not block
            received = time.monotonic()
            try:
                attachment = query.attachment
                meta = RequestMeta.parse(attachment.to_bytes() if attachment is not None else None)
                self._check_size(query, verb_contract)
            except BadRequestError as error:
                error.service, error.verb = self.name, verb_contract.name
                log.info("%s/%s refused a bad request: %s", self.name, verb_contract.name, error)
                self._refuse(query, error)
                return
            if verb_contract.inline:
                self._answer(query, key, verb_contract, handler, meta)
                return
            caller_timeout = meta.timeout_s is not None
            timeout_s = (
                meta.timeout_s if meta.timeout_s is not None else verb_contract.default_timeout_s
            )
            deadline = received + timeout_s
            with self._in_flight_changed:
                refusal = self._admission_refusal(
                    verb_contract.name, deadline, received, caller_timeout
                )
                if refusal is None:
                    ticket = self._admit(verb_contract.name, deadline, timeout_s, caller_timeout)
            if refusal is not None:
                self._refuse(query, BusyError(refusal, service=self.name, verb=verb_contract.name))
                return
            assert self._executor is not None
            self._executor.submit(self._work, ticket, query, key, verb_contract, handler, meta)

        return admit

    def _check_size(self, query: zenoh.Query, verb_contract: VerbContract) -> None:
        """BadRequestError when the payload is over the verb's limit (nothing decoded)."""
        payload = query.payload
        size = len(payload) if payload is not None else 0
        limit = self.settings.payload_limit(verb_contract.name, verb_contract.max_payload_bytes)
        if size > limit:
            raise BadRequestError(
                f"payload of {size} bytes exceeds the {limit}-byte limit of "
                f"{self.name}/{verb_contract.name} (configurable with LENSDFF_MAX_PAYLOAD)"
            )

    def _admission_refusal(
        self, verb: str, deadline: float, now: float, caller_timeout: bool
    ) -> str | None:
        """Why a request must be refused now (None: admit it). Holds `_in_flight_changed`."""
        if self._stop.is_set():
            return f"{self.name} is shutting down; retry on another instance or later"
        if self._in_flight >= self._capacity:
            return (
                f"{self.name} is at capacity ({self._capacity} requests in work or queued); "
                "retry later or add workers (LENSDFF_WORKERS)"
            )
        if self._in_flight < self.settings.workers:
            return None  # a free worker takes it at once
        ahead_s = sum(a.remaining_work_s(now) for a in self._admitted.values())
        expected_s = ahead_s / self.settings.workers + self._service_time_s.get(verb, 0.0)
        if now + expected_s > deadline:
            whose = "the caller's timeout" if caller_timeout else f"the default timeout of {verb}"
            return (
                f"{self.name} would not finish {verb} within {whose} of "
                f"{deadline - now:.3g} s: about {expected_s:.3g} s of work is queued with it "
                f"({self._in_flight} requests); retry later or with a longer timeout"
            )
        return None

    def _admit(self, verb: str, deadline: float, timeout_s: float, caller_timeout: bool) -> int:
        """Count a request in (holds `_in_flight_changed`); returns its ticket."""
        self._in_flight += 1
        ticket = next(self._tickets)
        self._admitted[ticket] = _Admitted(
            verb,
            self._service_time_s.get(verb, 0.0),
            deadline,
            timeout_s,
            caller_timeout,
            time.monotonic(),
        )
        return ticket

    def _refuse(self, query: zenoh.Query, error: LensdffError) -> None:
        with query:
            query.reply_err(error_payload(error), encoding=ENCODING_JSON)

    def _work(
        self,
        ticket: int,
        query: zenoh.Query,
        key: str,
        verb_contract: VerbContract,
        handler: Handler,
        meta: RequestMeta,
    ) -> None:
        started = time.monotonic()
        with self._in_flight_changed:
            admitted = self._admitted[ticket]
            admitted.started = started
        try:
            if started >= admitted.deadline:
                # Nobody waits for it any more: running it would only delay those who do.
                whose = (
                    "the caller's timeout_s"
                    if admitted.caller_timeout
                    else f"the default deadline of {verb_contract.name}"
                )
                log.info(
                    "%s/%s expired in the queue after %.3g s: not run",
                    self.name,
                    verb_contract.name,
                    started - admitted.admitted,
                )
                self._refuse(
                    query,
                    RequestTimeoutError(
                        f"{self.name} is overloaded: this {verb_contract.name} request waited "
                        f"{started - admitted.admitted:.3g} s in the queue, past its deadline "
                        f"({whose}, {admitted.timeout_s:.3g} s); it was not run",
                        service=self.name,
                        verb=verb_contract.name,
                    ),
                )
                return
            with deadline_scope(admitted.deadline), request_deadline.within(admitted.deadline):
                served = self._answer(query, key, verb_contract, handler, meta)
            if served:
                elapsed = time.monotonic() - started
                with self._in_flight_changed:
                    previous = self._service_time_s.get(verb_contract.name)
                    self._service_time_s[verb_contract.name] = (
                        elapsed
                        if previous is None
                        else previous + SERVICE_TIME_SMOOTHING * (elapsed - previous)
                    )
        finally:
            with self._in_flight_changed:
                self._in_flight -= 1
                del self._admitted[ticket]
                self._in_flight_changed.notify_all()

    def _answer(
        self,
        query: zenoh.Query,
        key: str,
        verb_contract: VerbContract,
        handler: Handler,
        meta: RequestMeta,
    ) -> bool:
        """Decode, handle, reply (ok or typed error); True when the handler gave a reply."""
        verb = verb_contract.name
        with query:
            try:
                payload = query.payload  # its size was checked at admission
                request = decode(
                    payload.to_bytes() if payload is not None else b"", verb_contract.request
                )
                # A write over HTTP (no client attachment) is refused: lensdff.shared.access.
                check_http_access(self.name, verb, request, anonymous=query.attachment is None)
                check_cost(self.name, verb_contract, request)
                reply = handler(request)
                if not isinstance(reply, verb_contract.reply):
                    raise InternalError(
                        f"handler returned {type(reply).__name__}, expected "
                        f"{verb_contract.reply.__name__}"
                    )
                body, encoding = encode_for_send(reply)
                echo = RequestMeta(request_id=meta.request_id).encode() if meta.request_id else None
                # Blocking congestion control, named rather than left to zenoh's reply
                # default: a multi-megabyte reply waits for the link instead of being dropped.
                query.reply(
                    key,
                    body,
                    encoding=encoding,
                    attachment=echo,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                return True
            except LensdffError as error:
                error.service = error.service or self.name
                error.verb = error.verb or verb
                if isinstance(error, BadRequestError):  # the caller's mistake: a note only
                    log.info("%s/%s refused a bad request: %s", self.name, verb, error)
                else:
                    log.warning("%s/%s: %s", self.name, verb, error)
                query.reply_err(error_payload(error), encoding=ENCODING_JSON)
            except Exception as error:  # a bug: report it typed, keep serving
                log.exception("%s/%s failed", self.name, verb)
                internal = InternalError(
                    f"{type(error).__name__}: {error} (see the {self.name} log)",
                    service=self.name,
                    verb=verb,
                )
                query.reply_err(error_payload(internal), encoding=ENCODING_JSON)
        return False

    # ---- common verbs ---------------------------------------------------------------
    def _health(self, _request: HealthRequest) -> Health:
        return Health(
            service=self.name,
            instance_id=self.instance_id,
            version=__version__,
            status="ok",
            uptime_s=time.monotonic() - self._started,
            pid=os.getpid(),
            prefix=self.settings.prefix,
            verbs=sorted(self._handlers),
            backends=self.backends(),
            workers=self.settings.workers,
            queue_depth=self._in_flight,
            queue_capacity=self._capacity,
        )

    def _ping(self, request: PingRequest) -> PingReply:
        if request.delay_s:
            cap = max(PING_DELAY_CAP_S, self.settings.debug_ping_delay_s)
            if request.delay_s > cap:
                raise BadRequestError(
                    f"ping delay_s of {request.delay_s:g} s is over this service's limit of "
                    f"{cap:g} s (longer delays are for debugging: the operator allows them "
                    "with LENSDFF_DEBUG_PING_DELAY_S)"
                )
            # Wakes at the deadline (then `timeout`: the worker is free) or on shutdown.
            end = time.monotonic() + request.delay_s
            while (left_s := end - time.monotonic()) > 0:
                remaining = request_deadline.remaining_s()
                if remaining is not None and remaining <= 0:
                    request_deadline.check_deadline("during its delay")
                if self._stop.wait(left_s if remaining is None else min(left_s, remaining)):
                    break
        return PingReply(service=self.name, payload=request.payload)


def configure_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
    )
    # zenoh-python may forward Rust log events to Python logging; per-message events on
    # the hot path would cost more than they tell.
    logging.getLogger("zenoh").setLevel(max(logging.WARNING, logging.getLogger().level))


def run_service(
    service_type: type[Service],
    argv: Sequence[str] | None = None,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """Console-script entry point: parse flags and environment, serve until stopped."""
    parser = argparse.ArgumentParser(
        prog=f"lensdff-{service_type.name}",
        description=f"LensDFF {service_type.name} service",
    )
    add_runtime_arguments(parser)
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        # Services retry forever by default: they may start before the router.
        settings = runtime_settings(args, connect_timeout_s=0)
    except ValueError as error:
        parser.error(str(error))
    configure_logging(settings.log_level, service_type.name)
    try:
        service = service_type.from_args(settings, args)
    except ValueError as error:  # a setting that makes no sense: say which, do not trace
        log.error("%s", error)
        return 2
    except LensdffError as error:  # e.g. weights missing
        log.error("%s", error)
        return 1
    try:
        service.run()
    except LensdffError as error:
        log.error("%s", error)
        return 1
    return 0
