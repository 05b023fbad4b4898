"""Which requests a query without the client's attachment may make: reads only, by default.

Every `Client` request carries a `RequestMeta` attachment. The REST plugin of zenohd
never sets one: it turns GET/POST `http://<router>:8000/<key>` into a Zenoh `get` with the
URL's parameters, the body as payload and the Content-Type as encoding, and nothing else
(plugins/zenoh-plugin-rest/src/lib.rs, `query`). So a query without an attachment is an
HTTP request, or a bare Zenoh `get` that chose to look like one; the attachment is the
one part of a query that HTTP cannot set.

Zenoh's own access control cannot make that distinction: its rules apply to the
transports of other processes (by interface, certificate name or user), and the REST
plugin's queries come from the router's own session, which no rule sees
(docs/experiments/2026-12-24-http-writes.md). Hence this check in the services.

Such an anonymous request may call the verbs in `HTTP_READS`, which change nothing and
whose work is bounded by their small payload limit, and the requests `HTTP_READ_WHEN`
says are reads (`tau` without a value, `ping` without a delay). Anything else, storing or
deleting demos, setting tallies or tau, holding a worker with a delay or a simulation,
is refused with a `bad_request` that names the setting. `LENSDFF_HTTP_ACCESS=all` on a
service turns HTTP writes back on for that service (docs/deployment.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Literal

from lensdff.shared.errors import BadRequestError
from lensdff.shared.settings import Settings, SettingsError, load_settings

# Verbs an anonymous (HTTP) request may call on a service; "*": on every service.
HTTP_READS: Mapping[str, frozenset[str]] = {
    "*": frozenset({"health"}),
    "distill": frozenset({"demos/list", "demos/get"}),
    "perception": frozenset({"embed_text"}),
    "evaluator": frozenset({"scene"}),
}
# Verbs that are reads for some requests only: verb -> whether this request is one.
HTTP_READ_WHEN: Mapping[str, Callable[[Any], bool]] = {
    "tau": lambda request: request.tau is None,  # reading a backend's tau
    "ping": lambda request: not request.delay_s,  # an echo that holds no worker
}


class AccessSettings(Settings):
    """LENSDFF_HTTP_ACCESS: `read` (default) or `all` (HTTP may also write)."""

    http_access: Literal["read", "all"] = "read"


def is_http_read(service: str, verb: str, request: Any) -> bool:
    """Whether an anonymous request may make this call under the default `read` access."""
    if verb in HTTP_READS["*"] or verb in HTTP_READS.get(service, frozenset()):
        return True
    when = HTTP_READ_WHEN.get(verb)
    return when is not None and when(request)


def check_http_access(
    service: str,
    verb: str,
    request: Any,
    *,
    anonymous: bool,
    env: Mapping[str, str] | None = None,
) -> None:
    """Refuse (BadRequestError) a write from a query without the client's attachment,
    unless LENSDFF_HTTP_ACCESS=all. `env`: read instead of os.environ (tests)."""
    if not anonymous or is_http_read(service, verb, request):
        return
    try:
        access = load_settings(AccessSettings, env).http_access
    except SettingsError as error:  # a bad value refuses, as `read` would
        raise BadRequestError(
            f"{service}/{verb} is refused over HTTP: {error} (read or all)",
            details={"setting": AccessSettings.variable("http_access")},
        ) from None
    if access == "all":
        return
    raise BadRequestError(
        f"{service}/{verb} changes data or holds a worker, and this query has no client "
        "attachment (it came over HTTP through the REST plugin, or from a bare zenoh get): "
        "send it with the lensdff client, or start the service with LENSDFF_HTTP_ACCESS=all "
        "to allow it over HTTP (docs/deployment.md)",
        details={"setting": AccessSettings.variable("http_access"), "http_access": access},
    )
