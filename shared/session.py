"""Opening a Zenoh session, retrying until the router is reachable.

A client-mode session fails at once when no router listens yet (containers and the local
stack start in any order), so services retry with a capped backoff.
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh
from lensdff.shared.config import ZenohSettings
from lensdff.shared.errors import UnavailableError

log = logging.getLogger(__name__)

_FIRST_RETRY_S = 0.1
_MAX_RETRY_S = 2.0


def open_session(settings: ZenohSettings, *, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a session per `settings`; retry for `connect_timeout_s` (0: until `stop` is set)."""
    config = settings.to_zenoh_config()
    deadline = (
        time.monotonic() + settings.connect_timeout_s if settings.connect_timeout_s > 0 else None
    )
    delay = _FIRST_RETRY_S
    attempt = 0
    while True:
        attempt += 1
        try:
            session = zenoh.open(config)
            if attempt > 1:
                log.info("zenoh session open after %d attempts", attempt)
            return session
        except zenoh.ZError as error:
            last_error = error
        now = time.monotonic()
        if (deadline is not None and now + delay > deadline) or (stop and stop.is_set()):
            raise UnavailableError(
                f"cannot open a zenoh {settings.mode} session to {settings.connect or '(scouting)'}"
                f" after {attempt} attempts: {last_error}. Is the router running "
                "(`lensdff stack up`, or LENSDFF_ZENOH_CONNECT pointing at yours)?"
            )
        if attempt in (1, 10) or attempt % 50 == 0:
            log.warning("router %s not reachable yet (%s); retrying", settings.connect, last_error)
        if stop is not None:
            stop.wait(delay)
        else:
            time.sleep(delay)
        delay = min(delay * 2, _MAX_RETRY_S)
