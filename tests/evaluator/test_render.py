"""The grasp picture: a PNG of the right size in which the hand is visible."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lensdff.evaluator.render import (
    example_wrap,
    grasp_from_json,
    grasp_to_json,
    render_grasp,
    render_grasp_main,
    render_grasp_png,
)
from lensdff.shared.errors import BadRequestError
from lensdff.shared.messages import Scene
from lensdff.shared.sim.scene import make_scene
from PIL import Image

WIDTH, HEIGHT = 160, 120


@pytest.fixture(scope="module")
def can_scene() -> Scene:
    return make_scene(3, ["soup can"], n_objects=1)


def test_png_has_the_size_asked_for_and_shows_the_hand(can_scene: Scene, tmp_path: Path) -> None:
    grasp = example_wrap(can_scene, "soup can")
    path = render_grasp_png(can_scene, "soup can", grasp, tmp_path / "grasp.png", WIDTH, HEIGHT)
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size == (WIDTH, HEIGHT)
        rgb = np.asarray(image.convert("RGB"))
    without_hand = render_grasp(can_scene, "soup can", grasp, WIDTH, HEIGHT, with_hand=False)
    changed = np.abs(rgb.astype(int) - without_hand.astype(int)).max(axis=-1) > 30
    assert changed.mean() > 0.03  # the palm and fingers cover a visible share of the view
    assert (changed.mean(axis=0) > 0).sum() > WIDTH // 10  # not a stray pixel or two


def test_closing_moves_the_fingers_in_the_picture(can_scene: Scene) -> None:
    grasp = example_wrap(can_scene, "soup can")
    closed = render_grasp(can_scene, "soup can", grasp, WIDTH, HEIGHT, settle=True)
    open_hand = render_grasp(can_scene, "soup can", grasp, WIDTH, HEIGHT, settle=False)
    assert (np.abs(closed.astype(int) - open_hand.astype(int)).max(axis=-1) > 30).mean() > 0.005


def test_grasp_files_round_trip_and_bad_ones_name_the_file(can_scene: Scene) -> None:
    grasp = example_wrap(can_scene, "soup can")
    again = grasp_from_json(grasp_to_json(grasp))
    np.testing.assert_array_equal(again.T_world_palm, grasp.T_world_palm)
    np.testing.assert_array_equal(again.joints_target_rad, grasp.joints_target_rad)
    with pytest.raises(BadRequestError, match="mine.json is not JSON"):
        grasp_from_json("{", "mine.json")
    with pytest.raises(BadRequestError, match="lacks joints_pre_rad"):
        grasp_from_json('{"T_world_palm": [], "joints_target_rad": []}', "mine.json")
    with pytest.raises(BadRequestError, match="not a valid grasp"):
        grasp_from_json(grasp_to_json(grasp).replace("cylindrical", "grab"), "mine.json")


def test_command_line_writes_the_png_and_refuses_unknown_objects(
    can_scene: Scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grasp_file = tmp_path / "grasp.json"
    grasp_file.write_text(grasp_to_json(example_wrap(can_scene, "soup can")))
    out = tmp_path / "cli.png"
    argv = ["--scene-seed", "3", "--object", "soup can", "--grasp-file", str(grasp_file)]
    assert render_grasp_main([*argv, "--out", str(out), "--width", "96", "--height", "72"]) == 0
    with Image.open(out) as image:
        assert image.size == (96, 72)
    assert render_grasp_main(["--object", "flying saucer", "--out", str(tmp_path / "x.png")]) == 2
    assert "flying saucer" in capsys.readouterr().err
