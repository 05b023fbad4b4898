"""The object library: categories by name and alias, and deterministic instances by seed."""

from __future__ import annotations

import logging
import os
import re
import threading
import zlib
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import trimesh
from lensdff.shared.sim.config import CATALOGUES_ENV, TABLE
from lensdff.shared.sim.objects.colours import PALETTE, jittered, nearest_colour_word
from lensdff.shared.sim.objects.model import (
    SPLITS,
    ObjectCategory,
    ObjectLibraryError,
    ObjectModel,
    ObjectPart,
    PartSpec,
    Split,
    article,
)

log = logging.getLogger(__name__)

BUILD_CACHE_SIZE = 256  # built instances kept per library (a few hundred kB each at most)


def normalise_name(name: str) -> str:
    """The form names and aliases are matched in: lower case, '_'/'-' as spaces, single spaces."""
    return re.sub(r"\s+", " ", re.sub(r"[_\-]", " ", name.strip().lower()))


class ObjectLibrary:
    """Object categories a scene can use, found by name or alias.

    `ObjectLibrary.builtin()` holds the built-in categories; `load_catalogue` adds a user's
    objects. Scenes store only (category, seed), so every process that rebuilds a scene must
    hold the same categories: `default_library()` also loads the catalogues named in the
    `LENSDFF_OBJECT_CATALOGUES` environment variable.
    """

    def __init__(self, categories: Iterable[ObjectCategory] = ()) -> None:
        self._categories: dict[str, ObjectCategory] = {}
        self._lookup: dict[str, str] = {}  # normalised name or alias -> category name
        self._cache: OrderedDict[tuple[str, int], ObjectModel] = OrderedDict()
        self._nominal_volume: dict[str, float] = {}
        self._lock = threading.Lock()
        for category in categories:
            self.add(category)

    @classmethod
    def builtin(cls) -> ObjectLibrary:
        """A fresh library with the built-in categories (see docs/objects.md)."""
        from lensdff.shared.sim.objects.builtin import BUILTIN_CATEGORIES

        return cls(BUILTIN_CATEGORIES)

    # ---- categories ------------------------------------------------------------------
    def add(self, category: ObjectCategory) -> None:
        """Register a category; its name and aliases must not clash with existing ones."""
        keys = [normalise_name(category.name)] + [normalise_name(a) for a in category.aliases]
        if normalise_name(TABLE.name) in keys:
            raise ObjectLibraryError(
                f"object {category.name!r}: {TABLE.name!r} is reserved for the table",
                path=None if category.source == "builtin" else category.source,
            )
        for key in keys:
            owner = self._lookup.get(key)
            if owner is not None and owner != category.name:
                raise ObjectLibraryError(
                    f"object {category.name!r}: the name or alias {key!r} already belongs "
                    f"to {owner!r} ({self._categories[owner].source}); choose another",
                    path=None if category.source == "builtin" else category.source,
                )
        if category.name in self._categories:
            raise ObjectLibraryError(
                f"object {category.name!r} is already in the library "
                f"(from {self._categories[category.name].source})",
                path=None if category.source == "builtin" else category.source,
            )
        self._categories[category.name] = category
        for key in keys:
            self._lookup[key] = category.name

    def load_catalogue(self, path: str | Path) -> list[str]:
        """Add a user catalogue (a folder with `catalogue.toml`, or the TOML file itself).

        Returns the names of the categories added. All or nothing: on an error nothing is
        added and `ObjectLibraryError` names the file and what is wrong.
        """
        from lensdff.shared.sim.objects.catalogue import read_catalogue

        categories = read_catalogue(path)
        trial = ObjectLibrary(self._categories.values())
        for category in categories:
            trial.add(category)  # raises before this library changes
        for category in categories:
            self.add(category)
        log.info("loaded %d objects from %s", len(categories), path)
        return [category.name for category in categories]

    def names(self, split: Split | Iterable[Split] | None = None) -> list[str]:
        """Category names in the order they were added (built-ins first).

        With `split` ("train", or several: `("validation", "held_out")`), only the categories
        of that split, in the same order (docs/perception.md).
        """
        if split is None:
            return list(self._categories)
        wanted = {split} if isinstance(split, str) else set(split)
        unknown = wanted - set(SPLITS)
        if unknown:
            raise ObjectLibraryError(
                f"unknown split(s) {sorted(unknown)}; splits: {', '.join(SPLITS)}"
            )
        return [name for name, category in self._categories.items() if category.split in wanted]

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and normalise_name(name) in self._lookup

    def __iter__(self) -> Iterator[ObjectCategory]:
        return iter(self._categories.values())

    def __len__(self) -> int:
        return len(self._categories)

    def resolve(self, name: str) -> str:
        """The category name for a name or alias ("soup" -> "soup can")."""
        key = normalise_name(name)
        if key not in self._lookup:
            raise ObjectLibraryError(
                f"unknown object {name!r}; known objects: {', '.join(self._categories)} "
                "(aliases work too; load a catalogue to add your own)"
            )
        return self._lookup[key]

    def category(self, name: str) -> ObjectCategory:
        return self._categories[self.resolve(name)]

    # ---- instances -------------------------------------------------------------------
    def build(self, name: str, seed: int = 0) -> ObjectModel:
        """The instance of a category for a seed: same (category, seed), same object."""
        category = self.category(name)
        key = (category.name, int(seed))
        with self._lock:
            cached = self._cache.get(key)
            if cached is not None:
                self._cache.move_to_end(key)
                return cached
        model = self._build(category, int(seed))
        with self._lock:
            self._cache[key] = model
            while len(self._cache) > BUILD_CACHE_SIZE:
                self._cache.popitem(last=False)
        return model

    def _build(self, category: ObjectCategory, seed: int) -> ObjectModel:
        rng = np.random.default_rng([seed & 0xFFFFFFFF, zlib.crc32(category.name.encode())])
        dims = {
            k: float(rng.uniform(*category.dimensions_m[k])) for k in sorted(category.dimensions_m)
        }
        colour_word = category.colours[int(rng.integers(len(category.colours)))]
        specs = _checked_specs(category, dims)
        weighted_volume = _weighted_volume(specs)
        mass_kg = (
            category.nominal_mass_kg * weighted_volume / self._nominal_weighted_volume(category)
        )
        instance_rgb = category.exact_rgb or _paint(colour_word, rng, category.jitter_colours)

        center = _recentring(specs)
        words = {
            "colour": colour_word,
            "name": category.name,
            "article": article(colour_word),
            "article_name": f"{article(category.name)} {category.name}",
        }
        parts = []
        for spec in specs:
            if spec.colour is None:
                part_word, part_rgb = colour_word, instance_rgb
            elif isinstance(spec.colour, str):
                part_word, part_rgb = spec.colour, _paint(spec.colour, rng, category.jitter_colours)
            else:
                part_rgb = (int(spec.colour[0]), int(spec.colour[1]), int(spec.colour[2]))
                part_word = nearest_colour_word(part_rgb)
            caption = spec.caption or category.part_caption_template.format(part=spec.name, **words)
            pieces = tuple(_moved(piece, center) for piece in spec.pieces)
            parts.append(
                ObjectPart(
                    name=spec.name,
                    caption=caption,
                    colour_word=part_word,
                    colour_rgb=part_rgb,
                    pieces=pieces,
                    relative_density=spec.relative_density,
                )
            )
        return ObjectModel(
            category=category.name,
            seed=seed,
            caption=category.caption_template.format(**words),
            colour_word=colour_word,
            colour_rgb=instance_rgb,
            mass_kg=float(mass_kg),
            friction=category.friction,
            parts=tuple(parts),
            aliases=category.aliases,
        )

    def _nominal_weighted_volume(self, category: ObjectCategory) -> float:
        with self._lock:
            if category.name in self._nominal_volume:
                return self._nominal_volume[category.name]
        nominal = {k: 0.5 * (lo + hi) for k, (lo, hi) in category.dimensions_m.items()}
        volume = _weighted_volume(_checked_specs(category, nominal))
        with self._lock:
            self._nominal_volume[category.name] = volume
        return volume


def _checked_specs(category: ObjectCategory, dims: dict[str, float]) -> list[PartSpec]:
    specs = category.build(dims)
    if not specs:
        raise ObjectLibraryError(f"object {category.name!r} has no parts")
    names = [spec.name for spec in specs]
    if len(set(names)) != len(names):
        raise ObjectLibraryError(f"object {category.name!r} has repeated part names: {names}")
    for spec in specs:
        if not spec.pieces:
            raise ObjectLibraryError(f"object {category.name!r}: part {spec.name!r} is empty")
        if isinstance(spec.colour, str) and spec.colour not in PALETTE:
            raise ObjectLibraryError(
                f"object {category.name!r}: part {spec.name!r} has unknown colour {spec.colour!r}"
            )
    return specs


def _weighted_volume(specs: list[PartSpec]) -> float:
    return float(sum(p.volume * spec.relative_density for spec in specs for p in spec.pieces))


def _paint(word: str, rng: np.random.Generator, jitter: bool) -> tuple[int, int, int]:
    return jittered(word, rng) if jitter else PALETTE[word]


def _recentring(specs: list[PartSpec]) -> np.ndarray:
    """The translation that puts the base at z = 0 and the bounding box centre on the z axis."""
    vertices = np.concatenate([piece.vertices for spec in specs for piece in spec.pieces])
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    return np.array([-(low[0] + high[0]) / 2, -(low[1] + high[1]) / 2, -low[2]])


def _moved(piece: trimesh.Trimesh, translation_m: np.ndarray) -> trimesh.Trimesh:
    moved = piece.copy()
    moved.apply_translation(translation_m)
    return moved


_default: ObjectLibrary | None = None
_default_lock = threading.Lock()


def default_library() -> ObjectLibrary:
    """The process-wide library: built-ins plus the catalogues in `LENSDFF_OBJECT_CATALOGUES`.

    Built once, on first use; later changes to the variable are not seen.
    """
    global _default
    with _default_lock:
        if _default is None:
            library = ObjectLibrary.builtin()
            for entry in os.environ.get(CATALOGUES_ENV, "").split(os.pathsep):
                if entry.strip():
                    library.load_catalogue(Path(entry.strip()).expanduser())
            _default = library
        return _default
