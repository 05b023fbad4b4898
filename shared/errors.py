"""Typed errors: what a service sends with `reply_err` and what the client raises.

Each has a stable `code` (the wire name) and a message a user can act on.
"""

from __future__ import annotations

from typing import Any, ClassVar


class LensdffError(Exception):
    """Base of every error that crosses the wire."""

    code: ClassVar[str] = "internal"

    def __init__(
        self,
        message: str,
        *,
        service: str | None = None,
        verb: str | None = None,
        details: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.service = service
        self.verb = verb
        self.details = details or {}

    def __str__(self) -> str:
        where = "/".join(part for part in (self.service, self.verb) if part)
        return f"[{self.code}{' ' + where if where else ''}] {self.message}"


class BadRequestError(LensdffError):
    """The request is malformed or invalid; fix it and send again."""

    code = "bad_request"


class NotFoundError(LensdffError):
    """The thing asked for (a demo, the prompted object in a view) does not exist."""

    code = "not_found"


class UnavailableError(LensdffError):
    """No service answered, or one it depends on is down."""

    code = "unavailable"


class BusyError(UnavailableError):
    """The service's queue is full; it refused at once rather than time out. Retry later."""

    code = "busy"


class RequestTimeoutError(LensdffError):
    """The service did not answer within the caller's timeout."""

    code = "timeout"


class InternalError(LensdffError):
    """A bug or unexpected failure inside the service (its log has the traceback)."""

    code = "internal"


ERROR_TYPES: dict[str, type[LensdffError]] = {
    cls.code: cls
    for cls in (
        BadRequestError,
        NotFoundError,
        UnavailableError,
        BusyError,
        RequestTimeoutError,
        InternalError,
    )
}
