"""A split deployment without Docker: two Zenoh routers on loopback, linked to each other.

Router A ("the GPU host") has perception alone; router B ("the robot host") links to A and
has distill, planner and evaluator. Each service knows only its own router's endpoint, so
every request below between the two sides crosses the router link, including the
planner's calls to perception during a `grasp`.

The last test runs the layout under the TLS profile: mutual TLS and the routers' access
control, with light services (health and ping) under their identities.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import make_stack
from deploy.grasp_check import record_then_grasp
from deploy.tls_profile import (
    client_as,
    make_certs,
    open_router,
    router_config,
    settings_as,
    start_service,
    wait_answers,
)
from lensdff.app.stack import LocalStack, free_port, tail
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.errors import RequestTimeoutError, UnavailableError
from lensdff.shared.keys import SERVICES

pytestmark = pytest.mark.slow

GPU_HOST_SERVICES = ("perception",)
ROBOT_HOST_SERVICES = tuple(s for s in SERVICES if s not in GPU_HOST_SERVICES)
PING_BYTES = 256 * 1024


@dataclass
class TwoRouters:
    gpu_host: LocalStack  # router A and perception
    robot_host: LocalStack  # the services attached to router B (started here, not by it)
    router_b: subprocess.Popen[bytes]


@pytest.fixture
def two_routers(tmp_path: Path) -> Iterator[TwoRouters]:
    gpu_host = make_stack(tmp_path / "gpu", services=GPU_HOST_SERVICES)
    robot_host = LocalStack(
        run_dir=tmp_path / "robot",
        port=free_port(),
        prefix=gpu_host.prefix,
        services=ROBOT_HOST_SERVICES,
        # Distill's demo store is this test's own, never the user's.
        env={"LENSDFF_DATA_DIR": str(tmp_path / "robot" / "data")},
    )
    robot_host.run_dir.mkdir(parents=True)
    router_b_log = robot_host.run_dir / "router-b.log"
    router_b: subprocess.Popen[bytes] | None = None
    try:
        gpu_host.up(timeout_s=120)
        with open(router_b_log, "ab") as log:
            router_b = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "lensdff.app.router",
                    "--listen",
                    robot_host.endpoint,
                    "--connect",
                    gpu_host.endpoint,
                ],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        robot_host._wait_port(timeout_s=15)
        for service in ROBOT_HOST_SERVICES:
            robot_host.start(service)  # clients of router B only
        robot_host.wait_healthy(timeout_s=120)
        yield TwoRouters(gpu_host, robot_host, router_b)
    finally:
        robot_host.down()
        if router_b is not None and router_b.poll() is None:
            os.kill(router_b.pid, signal.SIGTERM)
            try:
                router_b.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.kill(router_b.pid, signal.SIGKILL)
                router_b.wait(timeout=5)
        gpu_host.down()
        if router_b is not None and router_b.returncode not in (0, None):
            print(tail(router_b_log))


def requests_across_the_link(robot_client: Client, gpu_client: Client) -> None:
    """Requests that must cross the router link, from each side, then the real use: a
    demo recorded from the robot side (its views perceived on the GPU side) and a `grasp`
    whose planner (router B) calls perception (router A)."""
    for client in (robot_client, gpu_client):
        for service in SERVICES:
            health = client.request(service, "health", timeout_s=5)
            assert isinstance(health, m.Health) and health.service == service
    payload = np.random.default_rng(1).integers(0, 256, PING_BYTES, np.uint8)
    echo = robot_client.request("perception", "ping", m.PingRequest(payload=payload), timeout_s=10)
    assert isinstance(echo, m.PingReply) and np.array_equal(echo.payload, payload)
    reply = gpu_client.request(
        "evaluator",
        "scene",
        m.SceneRequest(seed=3, objects=["soup can"], n_objects=1),
        timeout_s=60,
    )
    assert isinstance(reply, m.SceneReply)
    assert [item.name for item in reply.scene.objects] == ["soup can"]

    started = time.monotonic()
    outcome = record_then_grasp(robot_client)
    timings = outcome.reply.timings_s
    # "perception" is perception's own `total` (from its reply, across the link), which is
    # shorter than the planner's whole call to it; had perception not answered, the
    # grasp would have failed with `unavailable` naming perception.
    assert 0 < timings["perception"] < timings["perception_call"], timings
    print(
        f"demo + grasp across the link: {time.monotonic() - started:.1f} s; grasp timings "
        + ", ".join(f"{k} {v:.2f} s" for k, v in sorted(timings.items()))
    )


def test_services_on_two_linked_routers_reach_each_other(two_routers: TwoRouters) -> None:
    gpu_host, robot_host = two_routers.gpu_host, two_routers.robot_host
    with robot_host.connect() as robot_client, gpu_host.connect() as gpu_client:
        # Each side sees the other side's instance ids: one instance per service in all.
        instances = {
            service: robot_client.request(service, "health").instance_id for service in SERVICES
        }
        assert len(set(instances.values())) == len(SERVICES)
        requests_across_the_link(robot_client, gpu_client)


def test_the_link_is_what_carries_the_requests(tmp_path: Path) -> None:
    """Without router B's link to A, router B's clients do not see perception."""
    gpu_host = make_stack(tmp_path / "gpu", services=GPU_HOST_SERVICES)
    lone_router = make_stack(tmp_path / "robot", services=())
    lone_router.prefix = gpu_host.prefix
    try:
        gpu_host.up(timeout_s=120)
        lone_router.up(timeout_s=30)  # a router of its own, linked to nothing
        with lone_router.connect() as client:
            with pytest.raises(UnavailableError):
                client.request("perception", "health", timeout_s=3)
    finally:
        lone_router.down()
        gpu_host.down()


def test_two_tls_routers_carry_requests_and_keep_each_identity_to_its_keys(
    tmp_path: Path,
) -> None:
    """The same layout under the TLS profile (docs/deployment.md, "Two routers with TLS"):
    routers A and B on router-tls.json5, each with its own router certificate, B linked
    to A with it; perception (its identity) on A; on B a client and the read-only client,
    and distill's identity running a planner. Requests cross the link with mutual TLS, and
    each router enforces the rules for the sessions linked to it."""
    certs = make_certs(tmp_path / "certs", "gpu", "robot")
    prefix = f"tls-{uuid.uuid4().hex[:8]}"
    a, b = f"tls/localhost:{free_port()}", f"tls/localhost:{free_port()}"
    router_a = open_router(router_config(certs, tmp_path, prefix, "gpu"), a)
    router_b = open_router(router_config(certs, tmp_path, prefix, "robot"), b, connect=(a,))
    perception = start_service("perception", settings_as(certs, "perception", a, prefix))
    impostor = start_service("planner", settings_as(certs, "distill", b, prefix))
    try:
        with (
            client_as(certs, "client", b, prefix) as client,
            client_as(certs, "reader", b, prefix) as reader,
            client_as(certs, "client", a, prefix) as gpu_client,
        ):
            wait_answers(client, "perception")
            payload = np.random.default_rng(2).integers(0, 256, PING_BYTES, np.uint8)
            echo = client.request("perception", "ping", m.PingRequest(payload=payload))
            assert isinstance(echo, m.PingReply) and np.array_equal(echo.payload, payload)
            assert reader.request("perception", "health", timeout_s=5).service == "perception"
            # The read-only identity's ping is refused by router B, its own router.
            with pytest.raises((UnavailableError, RequestTimeoutError)):
                reader.request("perception", "ping", m.PingRequest(), timeout_s=1.5)
            # Router B refused the impostor's planner keys: router A never learns of them.
            with pytest.raises((UnavailableError, RequestTimeoutError)):
                gpu_client.request("planner", "health", timeout_s=1.5)
    finally:
        impostor.stop()
        perception.stop()
        router_b.close()
        router_a.close()
