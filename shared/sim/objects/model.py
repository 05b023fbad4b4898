"""What an object is: named parts made of convex pieces, colour, mass, friction, captions.

An `ObjectCategory` is a generator ("mug"); `ObjectLibrary.build(category, seed)` turns it
into an `ObjectModel`, one concrete instance whose size and colour depend on the seed.

Object frame: z up; the object rests on its base at z = 0 in its canonical pose; x and y
are centred on the bounding box of the object (so a mug's origin lies between the body
axis and the handle). Long objects (hammer, banana, screwdriver) lie along x.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, cast, get_args

import numpy as np
import trimesh
from lensdff.shared.errors import BadRequestError
from scipy.spatial import ConvexHull

RGB = tuple[int, int, int]

# Which use a category may be put to (docs/perception.md): "train" categories are the ones
# the shipped vision model was trained on, "validation" ones tune open-set rules, "held_out"
# ones are for reporting only, "user" ones come from a user catalogue.
Split = Literal["train", "validation", "held_out", "user"]
SPLITS: tuple[Split, ...] = get_args(Split)


class ObjectLibraryError(BadRequestError, ValueError):
    """An unknown object name, or a user catalogue or mesh the library cannot use.

    A `ValueError` for plain Python callers and a `bad_request` for the services; when a
    file is at fault, `path` names it and the message starts with it.
    """

    def __init__(self, message: str, *, path: str | Path | None = None) -> None:
        text = f"{path}: {message}" if path is not None else message
        BadRequestError.__init__(
            self, text, details={"path": str(path)} if path is not None else None
        )
        self.path = Path(path) if path is not None else None


@dataclass(frozen=True)
class PartSpec:
    """One named part as a generator returns it, before colours are resolved.

    `colour`: None paints the part in the instance's colour (the one the caption names);
    a colour word or an RGB triple fixes it (a hammer's steel head).
    """

    name: str
    pieces: list[trimesh.Trimesh]
    colour: str | RGB | None = None
    relative_density: float = 1.0  # steel head vs wooden handle
    caption: str | None = None  # defaults to the category's part caption template


@dataclass(frozen=True)
class ObjectPart:
    """A named part of a built object: convex pieces in the object frame, one colour."""

    name: str
    caption: str  # "the handle of a mug"
    colour_word: str
    colour_rgb: RGB
    pieces: tuple[trimesh.Trimesh, ...]
    relative_density: float = 1.0


@dataclass(frozen=True)
class ObjectModel:
    """One concrete object: the union of its parts' convex pieces, in the object frame.

    The meshes are shared with the library's cache: treat them as read-only.
    """

    category: str
    seed: int
    caption: str  # "a red mug"
    colour_word: str
    colour_rgb: RGB
    mass_kg: float
    friction: float
    parts: tuple[ObjectPart, ...]
    aliases: tuple[str, ...] = ()

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(part.name for part in self.parts)

    def part(self, name: str) -> ObjectPart:
        for part in self.parts:
            if part.name == name:
                return part
        raise ObjectLibraryError(
            f"{self.category} has no part {name!r}; its parts: {', '.join(self.part_names)}"
        )

    def pieces(self) -> list[tuple[int, trimesh.Trimesh]]:
        """Every convex piece with the index of the part it belongs to, in part order."""
        return [(index, piece) for index, part in enumerate(self.parts) for piece in part.pieces]

    def piece_masses_kg(self, mass_kg: float | None = None) -> np.ndarray:
        """Mass of each piece, `(n_pieces,)`, by volume times the part's relative density.

        Pieces of one part may overlap a little; the sum still equals the object's mass.
        """
        total = self.mass_kg if mass_kg is None else mass_kg
        weights = np.array(
            [piece.volume * self.parts[index].relative_density for index, piece in self.pieces()]
        )
        return total * weights / weights.sum()

    def mesh(self) -> trimesh.Trimesh:
        """All pieces in one mesh (for rendering previews and surface tests, not physics)."""
        return cast(trimesh.Trimesh, trimesh.util.concatenate([p for _, p in self.pieces()]))

    @property
    def bounds_m(self) -> np.ndarray:
        """Axis-aligned bounds in the object frame, `(2, 3)`: min row, max row."""
        vertices = np.concatenate([piece.vertices for _, piece in self.pieces()])
        return np.stack([vertices.min(axis=0), vertices.max(axis=0)])

    @property
    def extents_m(self) -> np.ndarray:
        """Size of the axis-aligned bounding box, `(3,)` metres."""
        bounds = self.bounds_m
        return bounds[1] - bounds[0]

    @property
    def bounding_radius_m(self) -> float:
        """Radius of the sphere about the bounding-box centre that holds the object."""
        vertices = np.concatenate([piece.vertices for _, piece in self.pieces()])
        center = self.bounds_m.mean(axis=0)
        return float(np.linalg.norm(vertices - center, axis=1).max())

    def footprint_xy(self) -> np.ndarray:
        """The convex outline of the object seen from above, `(K, 2)` in the object frame."""
        vertices = np.concatenate([piece.vertices for _, piece in self.pieces()])[:, :2]
        hull = ConvexHull(vertices)
        return vertices[hull.vertices]


@dataclass(frozen=True)
class ObjectCategory:
    """A kind of object and how to generate instances of it.

    `dimensions_m` maps each dimension the generator reads to the (low, high) range a seed
    draws it from; `nominal_mass_kg` is the mass at the middle of every range, and an
    instance's mass scales with its volume. `build` turns the drawn dimensions into parts.
    `split` says what the category may be used for (docs/perception.md).
    """

    name: str
    aliases: tuple[str, ...]
    description: str
    colours: tuple[str, ...]  # colour words the instance colour is drawn from
    nominal_mass_kg: float
    friction: float
    build: Callable[[Mapping[str, float]], list[PartSpec]]
    dimensions_m: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    caption_template: str = "{article} {colour} {name}"
    part_caption_template: str = "the {part} of {article_name}"
    jitter_colours: bool = True  # user objects given an exact RGB keep it
    exact_rgb: RGB | None = None  # the instance colour's RGB, instead of the palette's
    source: str = "builtin"  # or the catalogue file that defined it
    split: Split = "train"

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ObjectLibraryError(
                f"object {self.name!r}: split must be one of {', '.join(SPLITS)}, "
                f"got {self.split!r}"
            )

    @property
    def varies_with_seed(self) -> bool:
        return bool(self.dimensions_m) or len(self.colours) > 1 or self.jitter_colours


def article(word: str) -> str:
    """'a' or 'an' for the word that follows."""
    return "an" if word[:1].lower() in "aeiou" else "a"
