"""`lensdff demo export` works on a store folder with no service: a wrong folder must say
so rather than create an empty store there and report 0 demos exported."""

from __future__ import annotations

from lensdff.app.cli import main
from lensdff.distill.store import DB_FILENAME, DemoStore


def test_export_from_a_folder_without_a_store_names_it_and_creates_nothing(tmp_path, capsys):
    missing = tmp_path / "not-a-store"
    out = tmp_path / "demos.export"

    code = main(["demo", "export", "--data-dir", str(missing), str(out)])

    assert code == 1
    error = capsys.readouterr().err
    assert str(missing) in error and DB_FILENAME in error
    assert not missing.exists() and not out.exists()


def test_export_from_an_empty_store_still_exports(tmp_path, capsys):
    with DemoStore(tmp_path):
        pass  # a store with no demos yet is a store
    out = tmp_path / "demos.export"

    code = main(["demo", "export", "--data-dir", str(tmp_path), str(out)])

    assert code == 0
    assert "exported 0 demos" in capsys.readouterr().out
    assert out.is_file()
