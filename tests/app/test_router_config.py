"""The embedded router keeps Zenoh shared memory off unless asked (docs/reliability.md),
and every session caps one message at the largest per-verb payload limit."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh
from lensdff.app import router
from lensdff.app.stack import free_port
from lensdff.shared.config import (
    MAX_MESSAGE_SIZE_KEY,
    MESSAGE_HEADROOM_BYTES,
    ZenohSettings,
    largest_payload_limit,
    max_message_size,
    runtime_settings,
)
from lensdff.shared.session import open_session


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


def test_every_session_caps_a_message_at_the_largest_verb_limit(tmp_path: Path) -> None:
    # Zenoh's default is 1 GiB; the stack's is the largest per-verb limit plus headroom.
    default = json.loads(ZenohSettings().to_zenoh_config().get_json(MAX_MESSAGE_SIZE_KEY))
    assert default == max_message_size() == largest_payload_limit() + MESSAGE_HEADROOM_BYTES
    cap = json.loads(router.RouterSettings().to_zenoh_config().get_json(MAX_MESSAGE_SIZE_KEY))
    assert cap == max_message_size()
    # An operator's larger payload limit raises it; a config file's own value is kept.
    raised = runtime_settings(env={"LENSDFF_MAX_PAYLOAD": "ping=100MiB"})
    assert raised.zenoh.max_message_size == 100 * 2**20 + MESSAGE_HEADROOM_BYTES
    own = tmp_path / "zenoh.json5"
    own.write_text("{transport: {link: {rx: {max_message_size: 5000000}}}}")
    kept = ZenohSettings(config_file=str(own)).to_zenoh_config()
    assert json.loads(kept.get_json(MAX_MESSAGE_SIZE_KEY)) == 5_000_000


def test_the_router_drops_a_message_over_its_cap() -> None:
    # The setting reaches zenoh: with a 1 MiB cap, 2 MiB never arrives, 512 KiB does.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cap = 2**20
    settings = router.RouterSettings(mode="router", listen=[endpoint], max_message_size=cap)
    hub = open_session(settings)
    sizes: list[int] = []
    try:
        server = open_session(ZenohSettings(connect=[endpoint]))
        client = open_session(ZenohSettings(connect=[endpoint]))
        try:

            def answer(query: zenoh.Query) -> None:
                sizes.append(len(query.payload or b""))
                query.reply(query.key_expr, b"ok")

            queryable = server.declare_queryable("cap/echo", answer)
            time.sleep(0.3)
            for size, answered in ((cap // 2, True), (2 * cap, False)):
                replies = list(client.get("cap/echo", payload=b"x" * size, timeout=2))
                assert any(r.ok is not None for r in replies) is answered, size
            queryable.undeclare()
        finally:
            client.close()
            server.close()
    finally:
        hub.close()
    assert sizes == [cap // 2]
