"""The deadline of the request being served, for handlers that run long.

The service runtime (`shared/runtime.py`) gives every request a deadline: the caller's
`timeout_s` (sent in the query's attachment), else the verb's default
(`VerbContract.default_timeout_s` in `shared/verbs.py`). It sets it around each handler
call with `within`. A handler that loops (trials, optimisation iterations, views) calls
`check_deadline()` between steps: once the deadline has passed it raises the typed
`timeout` error (`RequestTimeoutError`), the runtime sends it, and the worker is free for
the next request instead of finishing work nobody waits for.

    from lensdff.shared.deadline import check_deadline, remaining_s

    for step in range(iterations):
        check_deadline("optimising grasps")
        ...

The deadline is a `time.monotonic()` instant. On Linux that clock is the same in every
process of a host, so a handler may pass `current()` to a worker process, which wraps its
job in `within(deadline)` and checks it there too (`evaluator/workers.py`). The value is
held in a context variable: a thread or pool the handler starts does not inherit it;
pass `current()` along, as for a process. Outside a request there is no deadline and
`check_deadline()` does nothing, so library code may call it unconditionally.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

from lensdff.shared.errors import RequestTimeoutError

# Monotonic instant (time.monotonic() seconds) the request being served must be answered
# by; None outside a request.
_DEADLINE: ContextVar[float | None] = ContextVar("lensdff_handler_deadline", default=None)


@contextmanager
def within(deadline: float | None) -> Iterator[None]:
    """Run the block with `deadline` (monotonic seconds; None: none) as the request's."""
    token = _DEADLINE.set(deadline)
    try:
        yield
    finally:
        _DEADLINE.reset(token)


def current() -> float | None:
    """The deadline of the request being served (monotonic seconds), None outside one."""
    return _DEADLINE.get()


def remaining_s() -> float | None:
    """Seconds left before the deadline (negative once it has passed); None: no deadline."""
    deadline = _DEADLINE.get()
    return None if deadline is None else deadline - time.monotonic()


def expired() -> bool:
    """Whether the request being served has run past its deadline."""
    deadline = _DEADLINE.get()
    return deadline is not None and time.monotonic() >= deadline


def check_deadline(doing: str | None = None) -> None:
    """Raise `RequestTimeoutError` if the request's deadline has passed (else nothing).

    `doing` says where the work stopped ("after 12 of 40 trials"); the runtime adds the
    service and verb."""
    deadline = _DEADLINE.get()
    if deadline is None:
        return
    late_s = time.monotonic() - deadline
    if late_s >= 0:
        where = f" {doing}" if doing else ""
        raise RequestTimeoutError(
            f"the request ran past its deadline (by {late_s:.3g} s) and was stopped{where}; "
            "send it with a longer timeout_s or ask for less work"
        )
