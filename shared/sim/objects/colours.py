"""The colour words objects are painted and captioned with.

A caption says "a red mug", so every colour an object can take has a word a user would
use; the RGB values are what the renderer paints (before a small per-seed jitter).
"""

from __future__ import annotations

import numpy as np

RGB = tuple[int, int, int]

PALETTE: dict[str, RGB] = {
    "red": (200, 30, 35),
    "dark red": (120, 20, 30),
    "orange": (235, 120, 25),
    "yellow": (240, 205, 30),
    "light green": (150, 205, 90),
    "green": (40, 150, 60),
    "dark green": (25, 90, 40),
    "blue": (35, 85, 200),
    "light blue": (120, 180, 230),
    "navy": (25, 35, 95),
    "purple": (110, 45, 140),
    "pink": (235, 130, 170),
    "brown": (120, 75, 40),
    "tan": (200, 160, 110),
    "beige": (225, 210, 175),
    "white": (240, 240, 235),
    "grey": (130, 130, 135),
    "silver": (185, 188, 195),
    "black": (35, 35, 38),
}

JITTER_RGB = 12  # per-channel variation by seed; small enough that the word stays true


def colour_rgb(word: str) -> RGB:
    """The palette RGB of a colour word; KeyError lists the known words."""
    try:
        return PALETTE[word]
    except KeyError:
        raise KeyError(f"unknown colour {word!r}; known colours: {', '.join(PALETTE)}") from None


def jittered(word: str, rng: np.random.Generator) -> RGB:
    """The colour of `word` with a small deterministic variation drawn from `rng`."""
    base = np.array(colour_rgb(word), dtype=np.int64)
    offset = rng.integers(-JITTER_RGB, JITTER_RGB + 1, size=3)
    r, g, b = (int(v) for v in np.clip(base + offset, 0, 255))
    return (r, g, b)


def nearest_colour_word(rgb: tuple[int, int, int]) -> str:
    """The palette word closest to an RGB value (for user meshes given as RGB only)."""
    target = np.asarray(rgb, dtype=np.float64)
    return min(PALETTE, key=lambda word: float(np.sum((np.asarray(PALETTE[word]) - target) ** 2)))
