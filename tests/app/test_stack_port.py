"""The local stack refuses a router port that something else holds."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest
from lensdff.app.stack import LocalStack, port_in_use
from lensdff.shared.errors import UnavailableError


def test_a_taken_port_is_refused_before_anything_starts(tmp_path: Path) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        assert port_in_use(port)
        stack = LocalStack(run_dir=tmp_path, port=port)
        with pytest.raises(UnavailableError, match=f"port {port} is already in use"):
            stack.up(timeout_s=5)
        assert not stack.processes  # no router, no services joined someone else's router
    assert not port_in_use(port)


def test_a_port_a_stopped_router_left_in_time_wait_is_free() -> None:
    """`lensdff stack down` then `stack up` on the same port: the old router's closed
    connections linger in TIME_WAIT, which does not stop a new router from listening."""
    with socket.socket() as listener:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as zenohd's listener
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        client = socket.create_connection(("127.0.0.1", port))
        accepted, _ = listener.accept()
        accepted.close()  # the listening side closes first: its end enters TIME_WAIT
        client.recv(1)
        client.close()
    assert not port_in_use(port)


def test_a_process_started_but_not_yet_recorded_is_stopped_by_down(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A signal between a process's start and its entry in stack.json leaves nothing."""
    from lensdff.app import stack as stack_module

    class Cut(BaseException):
        pass

    def cut(pid: int) -> None:
        raise Cut  # where SIGTERM's SystemExit could land

    sleeper = [sys.executable, "-c", "import time; time.sleep(120)"]
    monkeypatch.setattr(stack_module, "_command", lambda name, endpoint: sleeper)
    monkeypatch.setattr(stack_module.psutil, "Process", cut)
    stack = LocalStack(run_dir=tmp_path)
    with pytest.raises(Cut):
        stack.start("router")
    assert not stack.processes
    (popen,) = stack._popens.values()
    assert popen.poll() is None
    stack.down()
    assert popen.poll() is not None
