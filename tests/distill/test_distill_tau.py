"""Tuned Eq. 2 thresholds kept next to the demo store (`<data dir>/tau.json`)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from lensdff.distill.domain import DistillConfig
from lensdff.distill.store import TAU_FILE, TauTable, read_tau_file, tau_key, write_tau_file
from lensdff.shared.errors import BadRequestError


def test_tau_keys_of_backend_families() -> None:
    assert tau_key("clip:clip-vit-base-patch16") == "clip"
    assert tau_key("embedded-minilm-v1@1a2b3c4d") == "embedded-minilm-v1"


def test_tau_file_round_trip_and_refusal(tmp_path: Path) -> None:
    path = tmp_path / "tau.json"
    assert read_tau_file(path) == {}
    write_tau_file(path, "embedded-minilm-v1", 0.55)
    write_tau_file(path, "clip:vit", 0.63)
    assert read_tau_file(path) == {"embedded-minilm-v1": 0.55, "clip:vit": 0.63}
    path.write_text('{"embedded-minilm-v1": 3}')
    with pytest.raises(BadRequestError, match="outside"):
        read_tau_file(path)


def test_tau_file_is_replaced_whole_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    path = tmp_path / "store" / TAU_FILE
    write_tau_file(path, "clip", 0.5)
    write_tau_file(path, "clip", 0.6)
    assert json.loads(path.read_text()) == {"clip": 0.6}
    assert os.listdir(path.parent) == [TAU_FILE]
    assert path.stat().st_mode & 0o777 == 0o644
    path.write_text("[1, 2]")
    with pytest.raises(BadRequestError, match="not a JSON object"):
        write_tau_file(path, "clip", 0.7)  # a malformed file is not overwritten silently
    assert path.read_text() == "[1, 2]"


def test_tau_table_prefers_the_backend_then_its_family_then_the_default(tmp_path: Path) -> None:
    table = TauTable(tmp_path)
    default = DistillConfig().tau_for
    assert table.tau("clip:vit-b16", default) == 0.63  # nothing tuned: the paper's
    table.set("clip", 0.4)
    assert table.tau("clip:vit-b16", default) == 0.4
    table.set("clip:vit-b16", 0.45)
    assert table.tau("clip:vit-b16", default) == 0.45 and table.lookup("clip:other") == 0.4
    assert table.read() == {"clip": 0.4, "clip:vit-b16": 0.45}
    # Another process rewrites the file: the table reads it again.
    (tmp_path / TAU_FILE).write_text('{"clip": 0.2}')
    os.utime(tmp_path / TAU_FILE, (1.0, 1.0))
    assert table.tau("clip:vit-b16", default) == 0.2
