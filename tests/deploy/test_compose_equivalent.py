"""The compose stack without Docker: the processes compose would start, with its environment.

Read from compose.yaml (and compose.tls.yaml): each service's environment (image ENV, then
`environment`), its entrypoint and its health-check command. The only translations are the
ones Docker itself makes: the router's name `zenoh:7447` becomes a free loopback port, a
mount target (`/data`, `/certs`) becomes a temporary directory, and zenohd becomes the
embedded zenoh-python router (the same config file, without the REST plugin, which
zenoh-python does not have). Then every service's health check runs, and requests cross:
health, ping, the HTTP examples of the README, and a demo recorded in simulation
followed by a `grasp` for a novel object (into the demo store on the temporary `/data`).
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest
import zenoh
from grasp_check import GraspOutcome, record_then_grasp
from lensdff.app.stack import free_port, tail
from lensdff.distill.config import DistillSettings
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.codec import ENCODING_FRAME, ENCODING_JSON, decode
from lensdff.shared.config import RuntimeSettings, ZenohSettings
from lensdff.shared.errors import UnavailableError
from lensdff.shared.keys import DEFAULT_PREFIX, SERVICES
from test_static import (
    COMPOSE,
    COMPOSE_TLS,
    REPO,
    ROUTER_SERVICE,
    client_services,
    default_services,
    load_compose,
    service_environment,
)
from tls_profile import make_certs, settings_as

pytestmark = pytest.mark.slow

VENV_BIN = Path(sys.executable).parent
README = REPO / "README.md"  # its checked block of HTTP requests
ROUTER_HOST_PORT = "zenoh:7447"
HEALTHY_WITHIN_S = 90.0
PING_BYTES = 64 * 1024


# ---- running what compose would run -----------------------------------------------------
@dataclass
class ComposeProcesses:
    """The router and services of one compose file set, as local processes."""

    run_dir: Path
    mounts: dict[str, Path]  # container path -> local directory
    host: str = "127.0.0.1"  # tls: the certificate's name, "localhost"
    port: int = field(default_factory=free_port)
    popens: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def localise(self, value: str) -> str:
        value = value.replace(ROUTER_HOST_PORT, f"{self.host}:{self.port}")
        for target, local in self.mounts.items():
            if value == target or value.startswith(target + "/"):
                return str(local) + value[len(target) :]
        return value

    def environment(self, compose_env: Mapping[str, str]) -> dict[str, str]:
        """Exactly the container's variables (localised), plus a PATH and a HOME."""
        env = {key: self.localise(value) for key, value in compose_env.items()}
        env["PATH"] = f"{VENV_BIN}:/usr/bin:/bin"
        env["HOME"] = str(self.run_dir / "home")
        return env

    def start(self, name: str, command: list[str], env: Mapping[str, str]) -> None:
        (self.run_dir / "home").mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / f"{name}.log", "ab") as log:
            self.popens[name] = subprocess.Popen(
                command,
                env=dict(env),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def start_router(self, router: dict[str, Any], config_text: str) -> None:
        """The embedded router on the compose router's config file (endpoints localised)."""
        config = self.run_dir / "router.json5"
        config.write_text(config_text)
        scheme = "tls" if "tls/" in config_text.split("listen", 1)[1][:80] else "tcp"
        assert router["command"][0] == "-c"
        self.start(
            ROUTER_SERVICE,
            [
                str(VENV_BIN / "lensdff-router"),
                "--listen",
                f"{scheme}/{self.host}:{self.port}",
                "--zenoh-config",
                str(config),
            ],
            {"PATH": f"{VENV_BIN}:/usr/bin:/bin", "HOME": str(self.run_dir)},
        )

    def start_service(self, name: str, service: dict[str, Any]) -> dict[str, str]:
        env = self.environment(service_environment(service))
        self.start(name, [str(VENV_BIN / f"lensdff-{service['build']['target']}")], env)
        return env

    def run_healthcheck(self, name: str, service: dict[str, Any], env: Mapping[str, str]) -> float:
        """Run the compose health check until it passes; seconds it took from now."""
        test = service["healthcheck"]["test"]
        assert test[0] == "CMD"
        command = [str(VENV_BIN / test[1]), *test[2:]]
        started = time.monotonic()
        while True:
            self.check_alive()
            result = subprocess.run(command, env=dict(env), capture_output=True, timeout=60)
            if result.returncode == 0:
                return time.monotonic() - started
            if time.monotonic() - started > HEALTHY_WITHIN_S:
                raise AssertionError(
                    f"{name}: health check {test[1:]} still failing after {HEALTHY_WITHIN_S} s:\n"
                    f"{result.stdout.decode()}{result.stderr.decode()}\n"
                    + tail(self.run_dir / f"{name}.log")
                )
            time.sleep(0.5)

    def check_alive(self) -> None:
        for name, popen in self.popens.items():
            if popen.poll() is not None:
                raise AssertionError(
                    f"{name} exited with {popen.returncode}:\n{tail(self.run_dir / f'{name}.log')}"
                )

    def client_settings(self, prefix: str, config_file: str | None = None) -> RuntimeSettings:
        return RuntimeSettings(
            prefix=prefix,
            zenoh=ZenohSettings(
                connect=[self.localise(f"{'tls' if config_file else 'tcp'}/{ROUTER_HOST_PORT}")],
                config_file=config_file,
                connect_timeout_s=10,
            ),
        )

    def down(self) -> None:
        services = [n for n in self.popens if n != ROUTER_SERVICE]
        for group in (services, [ROUTER_SERVICE]):
            for name in group:
                popen = self.popens.get(name)
                if popen is not None and popen.poll() is None:
                    os.kill(popen.pid, signal.SIGTERM)
            for name in group:
                popen = self.popens.get(name)
                if popen is None:
                    continue
                try:
                    popen.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.kill(popen.pid, signal.SIGKILL)
                    popen.wait(timeout=5)


def requests_through_the_stack(client: Client) -> GraspOutcome:
    """What a user does first with a fresh stack: health and ping of every service, an
    evaluator `scene`, then a demo recorded in simulation and a `grasp` of a novel object."""
    for service in SERVICES:
        health = client.request(service, "health", timeout_s=5)
        assert isinstance(health, m.Health) and health.service == service
        assert health.status == "ok" and health.prefix == client.keys.prefix
    payload = np.random.default_rng(0).integers(0, 256, PING_BYTES, np.uint8)
    for service in SERVICES:
        echo = client.request(service, "ping", m.PingRequest(payload=payload), timeout_s=10)
        assert isinstance(echo, m.PingReply) and np.array_equal(echo.payload, payload)
    reply = client.request(
        "evaluator",
        "scene",
        m.SceneRequest(seed=3, objects=["soup can"], n_objects=1),
        timeout_s=60,
    )
    assert isinstance(reply, m.SceneReply)
    assert [item.name for item in reply.scene.objects] == ["soup can"]

    started = time.monotonic()
    outcome = record_then_grasp(client)
    print(
        f"demo + grasp through the stack: {time.monotonic() - started:.1f} s; grasp timings "
        + ", ".join(f"{k} {v:.2f} s" for k, v in sorted(outcome.reply.timings_s.items()))
    )
    return outcome


def http_query(session: zenoh.Session, selector: str, body: dict[str, Any]) -> zenoh.Reply:
    """What the REST plugin sends for `curl -X POST -H 'Content-Type: application/json'
    -d BODY http://<router>:8000/SELECTOR`: a get with the body and its encoding, and no
    attachment (plugins/zenoh-plugin-rest/src/lib.rs, `query`). Its one reply."""
    replies = list(
        session.get(selector, payload=json.dumps(body).encode(), encoding=ENCODING_JSON, timeout=30)
    )
    assert len(replies) == 1, selector
    return replies[0]


def check_http_is_read_only(client: Client, demo_id: str) -> None:
    """Over HTTP a demo can be read and not deleted; the lensdff client deletes it."""
    keys, session = client.keys, client.session
    for verb, body in (
        ("demos/delete", {"demo_id": demo_id}),
        ("demos/validation", {"demo_id": demo_id, "held": 1, "grasps": 1}),
    ):
        refused = http_query(session, keys.verb("distill", verb), body)
        assert refused.err is not None, verb
        error = m.ErrorReply.model_validate(json.loads(refused.err.payload.to_bytes()))
        assert error.code == "bad_request", (verb, error)
        assert error.details["setting"] == "LENSDFF_HTTP_ACCESS", (verb, error)
    # Reads still work over HTTP, and the demo is still there.
    health = http_query(session, keys.verb("distill", "health"), {})
    assert health.ok is not None
    listed = http_query(session, keys.verb("distill", "demos/list"), {})
    assert listed.ok is not None
    assert [d["demo_id"] for d in json.loads(listed.ok.payload.to_bytes())["demos"]] == [demo_id]
    # A client of the stack (the attachment) may write.
    deleted = client.request("distill", "demos/delete", m.DemoDeleteRequest(demo_id=demo_id))
    assert isinstance(deleted, m.DemoDeleteReply) and deleted.demo_id == demo_id
    remaining = client.request("distill", "demos/list", m.DemoListRequest())
    assert isinstance(remaining, m.DemoList) and remaining.demos == []


# ---- the HTTP requests of the README, as the REST plugin would send them -------------------
@dataclass
class HttpExample:
    line: str
    selector: str  # key (+ "?parameters"), with the docs' prefix
    body: bytes | None
    content_type: str | None
    # "<Message>", "<N> x <Message>" (one reply each), "<Message> as frame" (a reply with
    # arrays: the plugin hands it over base64-encoded), or "ERROR <code>"
    expect: str


def http_examples(text: str) -> list[HttpExample]:
    """The `curl` lines in the README's checked block (between the two marker comments)."""
    block = text.split("<!-- http-examples: begin -->", 1)[1].split("<!-- http-examples: end -->")[
        0
    ]
    examples = []
    for line in block.splitlines():
        if not line.strip().startswith("curl "):
            continue
        command, _, expect = line.partition("# ->")
        words = shlex.split(command)
        url = next(w for w in words if w.startswith("http://"))
        body = words[words.index("-d") + 1].encode() if "-d" in words else None
        headers = [words[i + 1] for i, w in enumerate(words) if w == "-H"]
        content_type = next(
            (h.split(":", 1)[1].strip() for h in headers if h.lower().startswith("content-type")),
            None,
        )
        parts = urlsplit(url)
        selector = parts.path.lstrip("/") + (f"?{parts.query}" if parts.query else "")
        examples.append(HttpExample(line.strip(), selector, body, content_type, expect.strip()))
    return examples


def check_http_example(session: zenoh.Session, example: HttpExample, prefix: str) -> None:
    """Send the example as the REST plugin does (GET/POST -> get; body -> payload with the
    Content-Type as encoding) and check the reply the plugin would turn into JSON."""
    assert example.selector.startswith(f"{DEFAULT_PREFIX}/"), example.line
    selector = prefix + example.selector[len(DEFAULT_PREFIX) :]
    options: dict[str, Any] = {"timeout": 60.0}
    if example.body is not None:
        options.update(payload=example.body, encoding=example.content_type)
    replies = list(session.get(selector, **options))
    count, _, name = example.expect.rpartition(" x ")
    assert len(replies) == int(count or 1), f"{example.line}: {len(replies)} replies"
    if example.expect.startswith("ERROR"):
        reply = replies[0]
        assert reply.err is not None, example.line
        assert str(reply.err.encoding) == ENCODING_JSON
        error = m.ErrorReply.model_validate(json.loads(reply.err.payload.to_bytes()))
        assert error.code == example.expect.split()[1], (example.line, error)
        return
    name, as_frame, _ = name.partition(" as frame")
    for reply in replies:
        assert reply.ok is not None, f"{example.line}: {reply.err.payload.to_bytes()!r}"
        payload = reply.ok.payload.to_bytes()
        # The plugin embeds application/json payloads as JSON, anything else as base64.
        if as_frame:
            assert str(reply.ok.encoding) == ENCODING_FRAME, example.line
            decode(payload, m.message_types()[name])
        else:
            assert str(reply.ok.encoding) == ENCODING_JSON, example.line
            m.message_types()[name].model_validate(json.loads(payload))


# ---- the tests -----------------------------------------------------------------------------
@pytest.fixture
def processes(tmp_path: Path) -> Iterator[ComposeProcesses]:
    data = tmp_path / "data"
    data.mkdir()
    running = ComposeProcesses(run_dir=tmp_path, mounts={"/data": data})
    try:
        yield running
    finally:
        running.down()


def _router_config(compose: dict[str, Any]) -> str:
    router = compose["services"][ROUTER_SERVICE]
    path = router["command"][1]
    source = next(v.split(":")[0] for v in router["volumes"] if v.split(":")[1] == path)
    return (REPO / source).read_text()


def test_the_compose_stack_runs_its_health_checks_and_answers(processes: ComposeProcesses) -> None:
    prefix = f"test-{uuid.uuid4().hex[:8]}"
    compose = load_compose(COMPOSE, shell_env={"LENSDFF_PREFIX": prefix})
    services = {n: s for n, s in client_services(compose).items() if n in default_services(compose)}
    assert sorted(services) == sorted(SERVICES)

    processes.start_router(compose["services"][ROUTER_SERVICE], _router_config(compose))
    envs = {name: processes.start_service(name, service) for name, service in services.items()}
    for env in envs.values():
        assert env["LENSDFF_PREFIX"] == prefix
        assert env["LENSDFF_HOME"] == str(processes.mounts["/data"])
    # Distill's demo store lies on the (here temporary) `/data` mount, as in the container.
    store = DistillSettings.from_env(env=envs["distill"]).data_dir
    assert store.is_relative_to(processes.mounts["/data"]), store
    took = {name: processes.run_healthcheck(name, services[name], envs[name]) for name in services}
    print("health checks passed after", {n: f"{s:.1f} s" for n, s in took.items()})

    with Client.connect(processes.client_settings(prefix)) as client:
        outcome = requests_through_the_stack(client)
        examples = http_examples(README.read_text())
        assert len(examples) >= 4
        for example in examples:
            check_http_example(client.session, example, prefix)
        check_http_is_read_only(client, outcome.demo.demo_id)


def test_the_tls_override_admits_only_the_identities_of_the_ca(tmp_path: Path) -> None:
    certs = make_certs(tmp_path / "certs")
    data = tmp_path / "data"
    data.mkdir()
    processes = ComposeProcesses(
        run_dir=tmp_path, mounts={"/data": data, "/certs": certs}, host="localhost"
    )
    prefix = f"test-{uuid.uuid4().hex[:8]}"
    compose = load_compose(COMPOSE, COMPOSE_TLS, shell_env={"LENSDFF_PREFIX": prefix})
    router = compose["services"][ROUTER_SERVICE]
    # The router's identity folder, mounted at /certs/router; the rules under this prefix.
    source = next(v.split(":")[0] for v in router["volumes"] if v.split(":")[1] == "/certs/router")
    router_config = (
        _router_config(compose)
        .replace('"/certs/router/', f'"{certs / Path(source).name}/')
        .replace(f'"{DEFAULT_PREFIX}/', f'"{prefix}/')
    )
    try:
        processes.start_router(router, router_config)
        evaluator = compose["services"]["evaluator"]
        env = processes.start_service("evaluator", evaluator)
        assert env["LENSDFF_ZENOH_CONNECT"] == f"tls/localhost:{processes.port}"
        assert env["LENSDFF_ZENOH_CONFIG"] == str(certs / "evaluator" / "client.json5")
        processes.run_healthcheck("evaluator", evaluator, env)

        client_config = str(certs / "client" / "client.json5")
        with Client.connect(processes.client_settings(prefix, client_config)) as client:
            reply = client.request("evaluator", "scene", m.SceneRequest(seed=3, n_objects=1))
            assert isinstance(reply, m.SceneReply) and len(reply.scene.objects) == 1

        # Without a certificate (the CA alone), and over plain tcp, the router refuses.
        endpoint = f"tls/localhost:{processes.port}"
        refused = settings_as(certs, None, endpoint, prefix)
        plain = processes.client_settings(prefix, client_config)
        plain.zenoh.connect = [f"tcp/localhost:{processes.port}"]
        for settings in (refused, plain):
            settings.zenoh.connect_timeout_s = 2
            with pytest.raises(UnavailableError):
                Client.connect(settings)
    finally:
        processes.down()
