"""The TLS profile's access control, with real zenoh: certificates from make-dev-certs.sh,
the embedded router on docker/zenoh/router-tls.json5, and light services (the runtime's
health and ping, plus a stand-in `demos/delete`) under the identities a test gives them.

Each identity is a certificate's common name, which the router's rules know: a service
may declare queryables under <prefix>/<its own name>/** only, a client may only query,
the read-only client may query the reading verbs only.
"""

from __future__ import annotations

import subprocess
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from deploy.tls_profile import (
    client_as,
    make_certs,
    open_router,
    router_config,
    settings_as,
    start_service,
    wait_answers,
)
from lensdff.app.stack import free_port
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.errors import RequestTimeoutError, UnavailableError

pytestmark = pytest.mark.slow

# What a denied query or a query to a denied queryable looks like to the client: nothing
# answers (the router drops it), so no typed refusal reaches the caller.
NO_ANSWER = (UnavailableError, RequestTimeoutError)
SHORT_S = 1.5


@dataclass
class Profile:
    certs: Path
    endpoint: str
    prefix: str

    def client(self, identity: str | None) -> Client:
        return client_as(self.certs, identity, self.endpoint, self.prefix)


def _delete(request: m.DemoDeleteRequest) -> m.DemoDeleteReply:
    return m.DemoDeleteReply(demo_id=request.demo_id)


@pytest.fixture(scope="module")
def profile(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Profile]:
    run_dir = tmp_path_factory.mktemp("tls")
    certs = make_certs(run_dir / "certs")
    prefix = f"tls-{uuid.uuid4().hex[:8]}"
    endpoint = f"tls/localhost:{free_port()}"
    router = open_router(router_config(certs, run_dir, prefix), endpoint)
    distill = start_service(
        "distill", settings_as(certs, "distill", endpoint, prefix), {"demos/delete": _delete}
    )
    # Distill's identity running a planner: every queryable it declares is another's key.
    impostor = start_service("planner", settings_as(certs, "distill", endpoint, prefix))
    try:
        profile = Profile(certs, endpoint, prefix)
        with profile.client("client") as client:
            wait_answers(client, "distill")
        yield profile
    finally:
        impostor.stop()
        distill.stop()
        router.close()


def test_a_service_identity_cannot_serve_another_services_keys(profile: Profile) -> None:
    with profile.client("client") as client:
        assert client.request("distill", "health", timeout_s=5).service == "distill"
        # The impostor runs and declared lensdff/planner/*: the router refused them.
        with pytest.raises(NO_ANSWER):
            client.request("planner", "health", timeout_s=SHORT_S)
        # The planner's own identity may: the key was refused for the identity, not itself.
        planner = start_service(
            "planner", settings_as(profile.certs, "planner", profile.endpoint, profile.prefix)
        )
        try:
            wait_answers(client, "planner")
            assert client.request("planner", "health", timeout_s=5).service == "planner"
        finally:
            planner.stop()


def test_a_client_identity_may_only_query(profile: Profile) -> None:
    with profile.client("client") as client, profile.client("reader") as reader:
        ping = client.request("distill", "ping", m.PingRequest(), timeout_s=5)
        assert isinstance(ping, m.PingReply)
        # A client's queryable on a free key of the stack: declared, and refused.
        key = client.keys.verb("evaluator", "health")
        answered: list[str] = []
        queryable = client.session.declare_queryable(key, lambda q: answered.append(str(q)))
        try:
            with pytest.raises(NO_ANSWER):
                reader.request("evaluator", "health", timeout_s=SHORT_S)
        finally:
            queryable.undeclare()
        assert answered == []


def test_the_read_only_identity_reads_and_cannot_write(profile: Profile) -> None:
    delete = m.DemoDeleteRequest(demo_id="d-0")
    with profile.client("reader") as reader, profile.client("client") as client:
        assert reader.request("distill", "health", timeout_s=5).service == "distill"
        for verb, request in (("demos/delete", delete), ("ping", m.PingRequest())):
            with pytest.raises(NO_ANSWER):
                reader.request("distill", verb, request, timeout_s=SHORT_S)
        # The same write from the full client identity reaches distill.
        assert client.request("distill", "demos/delete", delete, timeout_s=5).demo_id == "d-0"


def test_no_certificate_and_plain_tcp_are_refused(profile: Profile) -> None:
    port = profile.endpoint.rsplit(":", 1)[1]
    for identity, endpoint in ((None, profile.endpoint), ("client", f"tcp/localhost:{port}")):
        settings = settings_as(profile.certs, identity, endpoint, profile.prefix)
        settings.zenoh.connect_timeout_s = 2
        with pytest.raises(UnavailableError):
            Client.connect(settings)


def test_identity_files_are_owner_only(profile: Profile) -> None:
    certs = profile.certs
    assert certs.stat().st_mode & 0o777 == 0o700
    keys = [certs / "ca-key.pem", *certs.glob("*/key.pem")]
    assert len(keys) == 1 + 1 + 4 + 2  # the CA, a router, four services, two clients
    assert all(key.stat().st_mode & 0o777 == 0o600 for key in keys)
    assert all(d.stat().st_mode & 0o777 == 0o700 for d in certs.iterdir() if d.is_dir())
    # Each certificate names its identity (the router's rules key on it).
    for identity, cn in (("distill", "lensdff-distill"), ("reader", "lensdff-reader")):
        subject = subprocess.run(
            ["openssl", "x509", "-noout", "-subject", "-in", str(certs / identity / "cert.pem")],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert subject.strip() == f"subject=CN = {cn}"
