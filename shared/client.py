"""The typed client: `request(service, verb, message, timeout_s)` -> typed reply or typed error."""

from __future__ import annotations

import json
import time
from types import TracebackType

import zenoh
from lensdff.shared.codec import decode, encode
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
        payload, encoding = encode(message)
        return self.request_bytes(service, verb, payload, encoding=encoding, timeout_s=timeout_s)

    def request_bytes(
        self,
        service: str,
        verb: str,
        payload: bytes,
        *,
        encoding: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> Message:
        """Send an already-encoded payload (diagnostics, tests, other encoders)."""
        verb_contract = contract(service, verb)
        key = self.keys.verb(service, verb)
        started = time.monotonic()
        replies = self.session.get(
            key,
            payload=payload,
            encoding=encoding,
            timeout=timeout_s,
            target=zenoh.QueryTarget.BEST_MATCHING,
            # Replies inherit the query's QoS: block rather than drop large messages.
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
