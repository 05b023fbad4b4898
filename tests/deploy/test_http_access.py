"""Which requests a query without the client's attachment (HTTP, through the REST
plugin) may make: shared/access.py. The live check is test_compose_equivalent.py's."""

from __future__ import annotations

import pytest
from lensdff.shared import messages as m
from lensdff.shared.access import HTTP_READS, check_http_access, is_http_read
from lensdff.shared.errors import BadRequestError
from lensdff.shared.keys import SERVICES
from lensdff.shared.verbs import contract, contracts

DELETE = m.DemoDeleteRequest(demo_id="d-1")


def test_writes_over_http_are_refused_by_default_naming_the_setting() -> None:
    for service, verb, request in (
        ("distill", "demos/delete", DELETE),
        ("distill", "demos/validation", m.DemoValidationRequest(demo_id="d-1", held=1, grasps=1)),
        ("distill", "tau", m.TauRequest(backend="b", tau=0.5)),
        ("planner", "ping", m.PingRequest(delay_s=0.5)),
    ):
        with pytest.raises(BadRequestError, match="LENSDFF_HTTP_ACCESS=all") as refused:
            check_http_access(service, verb, request, anonymous=True, env={})
        assert refused.value.details["setting"] == "LENSDFF_HTTP_ACCESS", verb
        # The same request from a client of the stack (it sends the attachment) passes.
        check_http_access(service, verb, request, anonymous=False, env={})


def test_reads_pass_over_http() -> None:
    check_http_access("planner", "health", m.HealthRequest(), anonymous=True, env={})
    check_http_access("distill", "demos/list", m.DemoListRequest(), anonymous=True, env={})
    check_http_access("distill", "tau", m.TauRequest(backend="b"), anonymous=True, env={})
    check_http_access("evaluator", "ping", m.PingRequest(), anonymous=True, env={})


def test_the_operator_may_allow_http_writes_and_a_bad_value_refuses() -> None:
    check_http_access(
        "distill", "demos/delete", DELETE, anonymous=True, env={"LENSDFF_HTTP_ACCESS": "all"}
    )
    with pytest.raises(BadRequestError, match="LENSDFF_HTTP_ACCESS='yes'"):
        check_http_access(
            "distill", "demos/delete", DELETE, anonymous=True, env={"LENSDFF_HTTP_ACCESS": "yes"}
        )


def test_every_verb_that_stores_or_computes_at_length_is_not_an_http_read() -> None:
    # Allow-list: a verb is readable over HTTP only when named, so a new verb is refused.
    for service in SERVICES:
        for verb in contracts(service):
            if verb in HTTP_READS["*"] or verb in HTTP_READS.get(service, ()):
                assert contract(service, verb).max_payload_bytes <= 256 * 1024, (service, verb)
    for service, verb in (
        ("distill", "demos/add"),
        ("distill", "field"),
        ("planner", "grasp"),
        ("evaluator", "evaluate"),
        ("perception", "perceive"),
    ):
        assert not is_http_read(service, verb, None), (service, verb)
