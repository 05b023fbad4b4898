"""The embedded router keeps Zenoh shared memory off unless asked (docs/reliability.md)."""

from __future__ import annotations

import pytest
from lensdff.app import router


def test_shared_memory_is_off_by_default_and_can_be_turned_on() -> None:
    off = router.RouterSettings().to_zenoh_config()
    assert off.get_json("transport/shared_memory/enabled") == "false"
    on = router.RouterSettings(shared_memory=True).to_zenoh_config()
    assert on.get_json("transport/shared_memory/enabled") == "true"


def test_a_bad_shared_memory_setting_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(router.SHARED_MEMORY_ENV, "bogus")
    with pytest.raises(SystemExit) as raised:
        router.main(["--listen", "tcp/127.0.0.1:0"])
    assert raised.value.code != 0
