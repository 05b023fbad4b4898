"""`pipeline_client` stops the local stack it started wherever a signal lands."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from lensdff.app import main_job
from lensdff.app.stack import LocalStack


class _Stopped(BaseException):
    """Stands for the SystemExit that SIGTERM's handler raises."""


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """LocalStack's start, stop and connect recorded instead of run."""
    seen: list[str] = []

    def up(self: LocalStack, timeout_s: float = 0.0) -> dict[str, object]:
        seen.append("up")
        return {}

    def down(self: LocalStack, timeout_s: float = 0.0) -> list[str]:
        seen.append("down")
        return []

    monkeypatch.setattr(LocalStack, "up", up)
    monkeypatch.setattr(LocalStack, "down", down)
    monkeypatch.setattr(main_job, "port_in_use", lambda port: False)
    return seen


def _args(tmp_path: Path) -> argparse.Namespace:
    return argparse.Namespace(run_dir=tmp_path / "stack", zenoh_connect=None)


def test_a_signal_on_the_stack_up_line_still_stops_the_stack(
    calls: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The line a supervisor waits for is the moment it is most likely to signal."""
    monkeypatch.delenv("LENSDFF_ZENOH_CONNECT", raising=False)

    def printing(*args: object, **kwargs: object) -> None:
        if str(args[0]).startswith("stack up in"):
            raise _Stopped

    monkeypatch.setattr(main_job, "print", printing, raising=False)
    with pytest.raises(_Stopped):
        with main_job.pipeline_client(_args(tmp_path)):
            pytest.fail("the stack was reported up")
    assert calls == ["up", "down"]


def test_a_failed_start_stops_the_stack_even_when_it_is_to_be_kept(
    calls: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("LENSDFF_ZENOH_CONNECT", raising=False)

    def failing(self: LocalStack, timeout_s: float = 0.0) -> dict[str, object]:
        calls.append("up")
        raise _Stopped

    monkeypatch.setattr(LocalStack, "up", failing)
    with pytest.raises(_Stopped):
        with main_job.pipeline_client(_args(tmp_path), keep_stack=True):
            pytest.fail("the stack was reported up")
    assert calls == ["up", "down"]
