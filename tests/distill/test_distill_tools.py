"""The offline store tool (`python -m lensdff.distill.tools`): export and import on the
store folder, the lines `lensdff demo export/import` print, its exit codes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lensdff.distill.store import DB_FILENAME, DemoRecord, DemoStore
from lensdff.distill.tools import main

MINILM = "embedded-minilm-v1@00000000"


def make_record(seed: int, object_name: str = "white mug") -> DemoRecord:
    rng = np.random.default_rng(seed)
    n, d = 20, 8
    return DemoRecord(
        object_name=object_name,
        prompt=f"a {object_name}",
        primitive="cylindrical",
        backend=MINILM,
        points_world=rng.normal(size=(n, 3)).astype(np.float32),
        normals_world=rng.normal(size=(n, 3)).astype(np.float32),
        colors_rgb=rng.integers(0, 256, (n, 3), dtype=np.uint8),
        features=rng.normal(size=(n, d)).astype(np.float16),
        language_feature=rng.normal(size=d).astype(np.float32),
        grasp=rng.normal(size=24).astype(np.float32),
        grasp_joints_pre=rng.uniform(0, 1, 15).astype(np.float32),
        grasp_joints_target=rng.uniform(0, 1, 15).astype(np.float32),
        grasp_feature=rng.normal(size=d).astype(np.float32),
    )


@pytest.fixture
def store_with_two(tmp_path: Path) -> tuple[Path, list[str]]:
    source = tmp_path / "robot_a"
    with DemoStore(source) as store:
        ids = [store.add(make_record(0)).demo_id, store.add(make_record(1, "apple")).demo_id]
    return source, ids


def test_export_then_import_round_trips(store_with_two, tmp_path, capsys):
    source, ids = store_with_two
    export = tmp_path / "demos.lensdff"
    assert main(["export", str(export), "--data-dir", str(source)]) == 0
    assert capsys.readouterr().out == f"exported 2 demos to {export}\n"
    target = tmp_path / "robot_b"
    assert main(["import", str(export), "--data-dir", str(target)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("imported 2 demos: ") and printed.endswith("\n")
    assert sorted(printed.removeprefix("imported 2 demos: ").strip().split(", ")) == sorted(ids)
    with DemoStore(source) as a, DemoStore(target) as b:
        for demo_id in ids:
            original, copied = a.get(demo_id), b.get(demo_id)
            for name, value in original.arrays().items():
                np.testing.assert_array_equal(copied.arrays()[name], value, err_msg=name)
    # Importing the same demos again is refused: exit 1, the ids named, nothing written.
    assert main(["import", str(export), "--data-dir", str(target)]) == 1
    assert "already in the store" in capsys.readouterr().err


def test_export_of_some_ids(store_with_two, tmp_path, capsys):
    source, ids = store_with_two
    export = tmp_path / "one.lensdff"
    assert main(["export", str(export), "--data-dir", str(source), "--ids", f" {ids[1]} "]) == 0
    assert capsys.readouterr().out == f"exported 1 demos to {export}\n"
    assert main(["import", str(export), "--data-dir", str(tmp_path / "c")]) == 0
    assert capsys.readouterr().out == f"imported 1 demos: {ids[1]}\n"
    assert main(["export", str(export), "--data-dir", str(source), "--ids", "no-such"]) == 1
    assert "no-such" in capsys.readouterr().err


def test_export_from_a_folder_without_a_store_names_it_and_creates_nothing(tmp_path, capsys):
    missing = tmp_path / "not-a-store"
    out = tmp_path / "demos.export"
    assert main(["export", "--data-dir", str(missing), str(out)]) == 1
    error = capsys.readouterr().err
    assert str(missing) in error and DB_FILENAME in error
    assert not missing.exists() and not out.exists()


def test_the_store_folder_defaults_to_the_services(store_with_two, tmp_path, monkeypatch):
    source, _ = store_with_two
    monkeypatch.setenv("LENSDFF_DATA_DIR", str(source))
    assert main(["export", str(tmp_path / "all.lensdff")]) == 0
    monkeypatch.delenv("LENSDFF_DATA_DIR")
    monkeypatch.setenv("LENSDFF_HOME", str(tmp_path / "home"))
    assert main(["import", str(tmp_path / "all.lensdff")]) == 0
    assert len(DemoStore(tmp_path / "home" / "data").list()) == 2


def test_the_module_runs_as_a_command(store_with_two, tmp_path):
    source, _ = store_with_two
    env = {k: v for k, v in os.environ.items() if not k.startswith("LENSDFF_")}
    command = [sys.executable, "-m", "lensdff.distill.tools"]
    export = tmp_path / "demos.lensdff"
    done = subprocess.run(
        [*command, "export", str(export), "--data-dir", str(source)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (done.returncode, done.stdout) == (0, f"exported 2 demos to {export}\n"), done.stderr
    junk = tmp_path / "junk.lensdff"
    junk.write_bytes(b"not a database")
    refused = subprocess.run(
        [*command, "import", str(junk), "--data-dir", str(tmp_path / "new")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert refused.returncode == 1 and refused.stderr.startswith("error: "), refused.stderr
    bad_flag = subprocess.run(
        [*command, "export"], env=env, capture_output=True, text=True, timeout=120
    )
    assert bad_flag.returncode == 2
