"""Fixtures shared by the whole suite: the real local stack as separate processes."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from lensdff.app.stack import LocalStack, free_port
from lensdff.shared.client import Client
from lensdff.shared.keys import SERVICES
from lensdff.shared.messages import MAX_PING_DELAY_S


def make_stack(
    run_dir: Path, services: tuple[str, ...] = SERVICES, env: dict[str, str] | None = None
) -> LocalStack:
    """A stack on a free loopback port under a unique prefix, so runs never cross-talk,
    with its demo store in the run folder (never the user's). Its services grant `ping`
    delays up to the message's maximum (a debug setting, off in a real stack): the tests
    hold workers with them."""
    return LocalStack(
        run_dir=run_dir,
        port=free_port(),
        prefix=f"test-{uuid.uuid4().hex[:8]}",
        services=services,
        env={
            "LENSDFF_DATA_DIR": str(run_dir / "data"),
            "LENSDFF_DEBUG_PING_DELAY_S": str(MAX_PING_DELAY_S),
            **(env or {}),
        },
    )


@pytest.fixture(scope="session")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    """Router + the four services, started once for the session, exactly as `stack up` does."""
    local = make_stack(tmp_path_factory.mktemp("stack"))
    local.up(timeout_s=180)
    try:
        yield local
    finally:
        local.down()


@pytest.fixture(scope="session")
def client(stack: LocalStack) -> Iterator[Client]:
    with stack.connect() as connected:
        yield connected


@pytest.fixture
def private_stack(tmp_path: Path) -> Iterator[LocalStack]:
    """A stack of one planner for tests that kill or reconfigure it (started by the test)."""
    local = make_stack(tmp_path, services=("planner",))
    try:
        yield local
    finally:
        local.down()
