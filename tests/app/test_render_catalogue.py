"""The catalogue script: a contact sheet and the docs table, regenerated from the library."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lensdff.app import render_catalogue
from lensdff.shared.sim.objects import ObjectLibrary
from PIL import Image


def test_contact_sheet_shows_each_object_on_its_tile():
    library = ObjectLibrary.builtin()
    sheet = np.asarray(render_catalogue.contact_sheet(library, ["mug", "banana"]))
    tile = render_catalogue.TILE_PX
    assert sheet.shape == (tile + render_catalogue.LABEL_PX, render_catalogue.COLUMNS * tile, 3)
    for column, name in enumerate(["mug", "banana"]):
        pixels = sheet[:tile, column * tile : (column + 1) * tile].reshape(-1, 3).astype(int)
        colour = np.array(library.build(name).colour_rgb)
        assert (np.abs(pixels - colour).sum(axis=1) < 120).mean() > 0.01, name


def test_table_has_a_row_per_category_and_the_script_writes_the_png(
    tmp_path: Path, capsys, monkeypatch
):
    monkeypatch.setattr(render_catalogue, "COLUMNS", 2)
    monkeypatch.setattr(render_catalogue, "SEEDS_FOR_RANGES", 2)
    library = ObjectLibrary.builtin()
    table = render_catalogue.category_table(library)
    assert len(table.splitlines()) == 2 + len(library)
    assert "| mug | cup," in table
    monkeypatch.setattr(ObjectLibrary, "names", lambda self: ["soup can", "plum"])
    assert render_catalogue.main([str(tmp_path), "--table"]) == 0
    assert "| soup can |" in capsys.readouterr().out
    assert Image.open(tmp_path / "catalogue.png").size[0] == 2 * render_catalogue.TILE_PX
