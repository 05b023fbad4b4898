"""Render every grasp primitive open (c = 0) and closed (c = 1) for docs/primitives.md.

    python -m lensdff.shared.hand.render_primitives docs/img/primitives

PyBullet's TinyRenderer in DIRECT mode (no display needed), joint states set directly (no
simulation), saved as PNG with Pillow. Each picture is a 2 x 2 sheet: open and closed
(columns) seen from the front, facing the palm, and from the thumb side (rows).
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet
from lensdff.shared.hand.params import NUM_HAND_JOINTS
from lensdff.shared.hand.primitives import closed_joints, open_joints
from lensdff.shared.hand.pybullet_hand import load_hand, reset_joints
from lensdff.shared.messages import PRIMITIVES
from PIL import Image, ImageDraw

logger = logging.getLogger(__name__)

PANEL_PX = 300
BACKGROUND_RGB = (255, 255, 255)


@dataclass(frozen=True)
class CameraView:
    """A look-at camera in the hand base frame (metres)."""

    name: str
    eye_base: tuple[float, float, float]
    target_base: tuple[float, float, float] = (0.05, 0.0, 0.11)
    up_base: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 42.0


VIEWS = (
    CameraView("front", eye_base=(0.36, -0.17, 0.20)),
    CameraView("thumb side", eye_base=(0.07, 0.40, 0.13)),
)


def render_hand(
    client_id: int, hand_joints: np.ndarray, view: CameraView, size_px: int
) -> np.ndarray:
    """(size, size, 3) uint8 picture of the hand (loaded in `client_id`) at `hand_joints`."""
    view_matrix = pybullet.computeViewMatrix(
        view.eye_base, view.target_base, view.up_base, physicsClientId=client_id
    )
    projection = pybullet.computeProjectionMatrixFOV(
        view.fov_deg, 1.0, 0.01, 3.0, physicsClientId=client_id
    )
    _, _, rgba, _, segmentation = pybullet.getCameraImage(
        size_px,
        size_px,
        view_matrix,
        projection,
        renderer=pybullet.ER_TINY_RENDERER,
        lightDirection=[1.0, -0.5, 2.0],
        shadow=0,
        physicsClientId=client_id,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(size_px, size_px, 4)[..., :3].copy()
    background = np.asarray(segmentation).reshape(size_px, size_px) < 0
    rgb[background] = BACKGROUND_RGB
    return rgb


def primitive_sheet(client_id: int, hand, primitive: str) -> Image.Image:
    """A 2 x 2 sheet: columns open / closed, rows the `VIEWS`."""
    poses = (("open (c = 0)", open_joints(primitive)), ("closed (c = 1)", closed_joints(primitive)))
    sheet = Image.new("RGB", (2 * PANEL_PX, len(VIEWS) * PANEL_PX + 24), BACKGROUND_RGB)
    draw = ImageDraw.Draw(sheet)
    draw.text((8, 6), f"{primitive}", fill=(0, 0, 0))
    for column, (label, hand_joints) in enumerate(poses):
        reset_joints(hand, hand_joints)
        for row, view in enumerate(VIEWS):
            panel = Image.fromarray(render_hand(client_id, hand_joints, view, PANEL_PX))
            sheet.paste(panel, (column * PANEL_PX, 24 + row * PANEL_PX))
            draw.text(
                (column * PANEL_PX + 8, 24 + row * PANEL_PX + 4),
                f"{label}, {view.name}",
                fill=(60, 60, 60),
            )
    return sheet


def render_all(out_dir: Path) -> list[Path]:
    """Write `<primitive>.png` for every primitive and `hand.png` (all joints zero)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    client_id = pybullet.connect(pybullet.DIRECT)
    written = []
    try:
        hand = load_hand(client_id)
        reset_joints(hand, np.zeros(NUM_HAND_JOINTS))
        overview = Image.new("RGB", (2 * PANEL_PX, PANEL_PX), BACKGROUND_RGB)
        for column, view in enumerate(VIEWS):
            panel = render_hand(client_id, np.zeros(NUM_HAND_JOINTS), view, PANEL_PX)
            overview.paste(Image.fromarray(panel), (column * PANEL_PX, 0))
        path = out_dir / "hand.png"
        overview.save(path, optimize=True)
        written.append(path)
        for primitive in PRIMITIVES:
            path = out_dir / f"{primitive}.png"
            primitive_sheet(client_id, hand, primitive).save(path, optimize=True)
            written.append(path)
    finally:
        pybullet.disconnect(client_id)
    for path in written:
        logger.info("wrote %s (%d KB)", path, path.stat().st_size // 1024)
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path, help="folder for the PNGs")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    render_all(args.out_dir)


if __name__ == "__main__":
    main()
