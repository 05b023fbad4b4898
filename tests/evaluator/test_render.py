"""The grasp picture: a PNG of the right size in which the hand is visible, the same from
the `render` verb as from `render_grasp_png`."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from lensdff.evaluator.config import EvaluatorSettings
from lensdff.evaluator.render import (
    example_wrap,
    grasp_from_json,
    grasp_to_json,
    render_grasp,
    render_grasp_main,
    render_grasp_png,
)
from lensdff.evaluator.service import EvaluatorService
from lensdff.shared import codec
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import BadRequestError
from lensdff.shared.messages import RenderReply, RenderRequest, Scene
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


@pytest.fixture(scope="module")
def service() -> Iterator[EvaluatorService]:
    """The evaluator without a session: its verbs called directly, in its worker processes."""
    evaluator = EvaluatorService(RuntimeSettings(), EvaluatorSettings(workers=1))
    yield evaluator
    evaluator.close()


@pytest.mark.parametrize(
    ("width", "height", "settle"), [(WIDTH, HEIGHT, True), (480, 360, True), (WIDTH, HEIGHT, False)]
)
def test_the_render_verb_gives_the_png_of_render_grasp_png(
    service: EvaluatorService,
    can_scene: Scene,
    tmp_path: Path,
    width: int,
    height: int,
    settle: bool,
) -> None:
    grasp = example_wrap(can_scene, "soup can")
    request = RenderRequest(
        scene=can_scene, target="soup can", grasp=grasp, width=width, height=height, settle=settle
    )
    # Through the wire codec, as a client receives it.
    reply = codec.decode(codec.encode_frame(service.render(request)), RenderReply)
    assert isinstance(reply, RenderReply) and reply.rgb.shape == (height, width, 3)
    assert (reply.contacts is not None) == settle
    direct = render_grasp_png(
        can_scene, "soup can", grasp, tmp_path / "direct.png", width, height, settle=settle
    )
    via_verb = tmp_path / "verb.png"
    Image.fromarray(np.asarray(reply.rgb), mode="RGB").save(via_verb, format="PNG")
    assert via_verb.read_bytes() == direct.read_bytes()


def test_the_render_verb_refuses_unknown_targets_and_bent_joints(
    service: EvaluatorService, can_scene: Scene
) -> None:
    grasp = example_wrap(can_scene, "soup can")
    with pytest.raises(BadRequestError, match="no object 'mug'"):
        service.render(RenderRequest(scene=can_scene, target="mug", grasp=grasp))
    joints = grasp.joints_target_rad.copy()
    joints[4] = 2.5  # index j1 beyond 85 degrees
    bent = grasp.model_copy(update={"joints_target_rad": joints})
    with pytest.raises(BadRequestError, match="index_j1"):
        service.render(RenderRequest(scene=can_scene, target="soup can", grasp=bent))


def test_the_offline_command_runs_as_a_module(can_scene: Scene, tmp_path: Path) -> None:
    """`python -m lensdff.evaluator.render` takes `lensdff render-grasp`'s flags."""
    out = tmp_path / "module.png"
    done = subprocess.run(
        [sys.executable, "-m", "lensdff.evaluator.render", "--out", str(out), "--width", "64"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    with Image.open(out) as image:
        assert image.size == (64, 480)
