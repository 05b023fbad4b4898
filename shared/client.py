"""The typed client: `request(service, verb, message, timeout_s)` -> typed reply or typed error."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from types import TracebackType

import pydantic_core
import zenoh
from lensdff.shared.codec import decode, encode_for_send
from lensdff.shared.config import RuntimeSettings, runtime_settings
from lensdff.shared.errors import (
    ERROR_TYPES,
    BadRequestError,
    InternalError,
    LensdffError,
    RequestTimeoutError,
    UnavailableError,
)
from lensdff.shared.keys import DEFAULT_PREFIX, KeySpace
from lensdff.shared.messages import ErrorReply, Message
from lensdff.shared.session import open_session
from lensdff.shared.verbs import contract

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


class Client:
    """Talks to LensDFF services over one Zenoh session (thread-safe)."""

    def __init__(
        self, session: zenoh.Session, prefix: str = DEFAULT_PREFIX, *, owns_session: bool = False
    ) -> None:
        self.session = session
        self.keys = KeySpace(prefix)
        self._owns_session = owns_session

    @classmethod
    def connect(cls, settings: RuntimeSettings | None = None) -> Client:
        """Open a session from settings (default: LENSDFF_* environment variables)."""
        settings = settings or runtime_settings()
        return cls(open_session(settings.zenoh), settings.prefix, owns_session=True)

    def close(self) -> None:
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

    def request(
        self,
        service: str,
        verb: str,
        message: Message | None = None,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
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
        return self.request_bytes(service, verb, payload, encoding=encoding, timeout_s=timeout_s)

    def request_bytes(
        self,
        service: str,
        verb: str,
        payload: bytes | bytearray,
        *,
        encoding: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> Message:
        """Send an already-encoded payload (diagnostics, tests, other encoders).

        Called while serving a request (a service calling another), the timeout is cut
        to what remains of that request's budget, so the caller hears why in time.
        """
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a positive number of seconds, not {timeout_s!r}")
        verb_contract = contract(service, verb)
        key = self.keys.verb(service, verb)
        timeout_s = budgeted_timeout(float(timeout_s), service, verb)
        started = time.monotonic()
        replies = self.session.get(
            key,
            payload=payload,
            encoding=encoding,
            timeout=timeout_s,
            attachment=RequestMeta(timeout_s).encode(),
            target=zenoh.QueryTarget.BEST_MATCHING,
            # Block rather than drop a large request (the services reply with BLOCK too).
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        for reply in replies:
            if reply.ok is not None:
                try:
                    return decode(reply.ok.payload.to_bytes(), verb_contract.reply)
                except BadRequestError as error:
                    raise InternalError(
                        f"{service}/{verb} sent a reply this client cannot read: "
                        f"{error.message} (version mismatch between client and service?)",
                        service=service,
                        verb=verb,
                    ) from None
            assert reply.err is not None
            raise _error_from_reply(reply.err.payload.to_bytes(), service, verb, timeout_s)
        elapsed = time.monotonic() - started
        if elapsed >= _TIMED_OUT_FRACTION * timeout_s:
            raise _timeout(service, verb, timeout_s)
        raise UnavailableError(
            f"no {service} service answered at {key!r}: is it running and on the same router "
            f"and prefix ({self.keys.prefix!r})? `lensdff health` lists what is up",
            service=service,
            verb=verb,
        )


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
