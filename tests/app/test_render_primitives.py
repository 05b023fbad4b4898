"""The documentation renderer draws the hand (a small picture, to stay fast)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet
from lensdff.app.render_primitives import (
    BACKGROUND_RGB,
    BEGIN_MARKER,
    END_MARKER,
    VIEWS,
    primitives_markdown,
    render_hand,
)
from lensdff.shared.hand.primitives import closed_joints
from lensdff.shared.hand.pybullet_hand import load_hand, reset_joints
from lensdff.shared.messages import PRIMITIVES


def test_render_shows_the_hand():
    client_id = pybullet.connect(pybullet.DIRECT)
    try:
        hand = load_hand(client_id)
        reset_joints(hand, closed_joints("pinch"))
        picture = render_hand(client_id, closed_joints("pinch"), VIEWS[0], 64)
    finally:
        pybullet.disconnect(client_id)
    assert picture.shape == (64, 64, 3) and picture.dtype == np.uint8
    foreground = np.any(picture != BACKGROUND_RGB, axis=-1)
    assert 0.05 < foreground.mean() < 0.9  # the hand fills part of the frame


def test_docs_tables_match_the_primitive_table():
    """docs/primitives.md shows the current table (regenerate with the module's --markdown)."""
    docs = Path(__file__).resolve().parents[2] / "docs" / "primitives.md"
    text = docs.read_text()
    generated = text[text.index(BEGIN_MARKER) + len(BEGIN_MARKER) : text.index(END_MARKER)]
    assert generated.strip() == primitives_markdown().strip()
    for name in PRIMITIVES:
        assert (docs.parent / "img" / "primitives" / f"{name}.png").is_file()
