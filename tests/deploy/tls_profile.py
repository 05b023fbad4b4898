"""The TLS profile on this host: certificates from make-dev-certs.sh, routers on
router-tls.json5, and light services (health, ping and what a test adds) under any identity.

Imported by tests/integration/test_tls_access.py, tests/integration/test_two_routers.py
and tests/deploy/test_compose_equivalent.py.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from lensdff.app.router import RouterSettings
from lensdff.shared.client import Client
from lensdff.shared.config import RuntimeSettings, ZenohSettings
from lensdff.shared.errors import LensdffError
from lensdff.shared.keys import DEFAULT_PREFIX
from lensdff.shared.runtime import Service
from lensdff.shared.session import open_session

REPO = Path(__file__).resolve().parents[2]
MAKE_CERTS = REPO / "docker" / "zenoh" / "make-dev-certs.sh"
ROUTER_TLS = REPO / "docker" / "zenoh" / "router-tls.json5"


def make_certs(out_dir: Path, *routers: str) -> Path:
    """Run make-dev-certs.sh into `out_dir`, paths in the configs local (CERTS_DIR)."""
    subprocess.run(
        ["bash", str(MAKE_CERTS), str(out_dir), *routers],
        env={"PATH": "/usr/bin:/bin", "CERTS_DIR": str(out_dir)},
        check=True,
        capture_output=True,
    )
    return out_dir


def router_config(certs: Path, run_dir: Path, prefix: str, router: str = "zenoh") -> Path:
    """router-tls.json5 with the mount /certs/router as `certs/router-<router>` and the
    keys under `prefix` instead of lensdff (what docs/deployment.md tells an operator)."""
    text = ROUTER_TLS.read_text().replace('"/certs/router/', f'"{certs}/router-{router}/')
    text = text.replace(f'"{DEFAULT_PREFIX}/', f'"{prefix}/')
    path = run_dir / f"router-{router}.json5"
    path.write_text(text)
    return path


def open_router(config: Path, listen: str, connect: tuple[str, ...] = ()) -> zenoh.Session:
    """An embedded router (as `lensdff-router --zenoh-config`) in this process."""
    settings = RouterSettings(
        mode="router",
        listen=[listen],
        connect=list(connect),
        config_file=str(config),
        connect_timeout_s=10,
    )
    return open_session(settings)


def settings_as(certs: Path, identity: str | None, endpoint: str, prefix: str) -> RuntimeSettings:
    """A process's settings with `identity`'s client.json5 (None: the CA, no certificate)."""
    config = certs / identity / "client.json5" if identity else None
    if identity is None:
        config = certs / "no-certificate.json5"
        config.write_text(
            '{transport: {link: {tls: {root_ca_certificate: "%s"}}}}' % (certs / "ca.pem")
        )
    return RuntimeSettings(
        prefix=prefix,
        zenoh=ZenohSettings(connect=[endpoint], config_file=str(config), connect_timeout_s=5),
        workers=1,
        queue_size=2,
        shutdown_grace_s=1,
    )


def client_as(certs: Path, identity: str | None, endpoint: str, prefix: str) -> Client:
    return Client.connect(settings_as(certs, identity, endpoint, prefix))


@dataclass
class LightService:
    """A `Service` named `name` (health, ping and `verbs`), run on a thread."""

    service: Service
    thread: threading.Thread

    def stop(self) -> None:
        self.service.request_stop()
        self.thread.join(timeout=10)


def start_service(
    name: str,
    settings: RuntimeSettings,
    verbs: dict[str, Callable[[Any], Any]] | None = None,
) -> LightService:
    service_type = type(f"Light{name.title()}", (Service,), {"name": name})
    service = service_type(settings)
    for verb, handler in (verbs or {}).items():
        service.serve(verb, handler)
    thread = threading.Thread(target=service.run, name=f"light-{name}", daemon=True)
    thread.start()
    return LightService(service, thread)


def wait_answers(client: Client, service: str, within_s: float = 15.0) -> None:
    """Until `service` answers health through `client` (its queryables are declared)."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            client.request(service, "health", timeout_s=2)
            return
        except LensdffError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
