"""What a vision model was trained on: category names, their aliases, their part names.

A trained backend knows only the categories its training rendered and captioned; the
category check (`lensdff.perception.select.CategoryCheck`) and the other rules that name
categories or parts apply to those alone. The training writes its `Vocabulary` into every
weights file (`lensdff.perception.training`); a file without one is a captions-v1 file,
whose vocabulary is `CAPTIONS_V1_VOCABULARY`. An open-vocabulary backend (CLIP) has none:
for it, every category of the object library counts as known (`known_vocabulary`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from lensdff.shared.sim.objects import normalise_name
from lensdff.shared.sim.objects.library import ObjectLibrary


@dataclass(frozen=True)
class TrainedCategory:
    """One category of a vocabulary: its name, the aliases and the part names captioned."""

    name: str
    aliases: tuple[str, ...] = ()
    parts: tuple[str, ...] = ()


@dataclass(frozen=True)
class Vocabulary:
    """The categories a model saw, in the training's order."""

    categories: tuple[TrainedCategory, ...]

    def __post_init__(self) -> None:
        names = [normalise_name(c.name) for c in self.categories]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"a vocabulary needs distinct category names, got {names}")

    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.categories)

    def knows(self, name: str) -> bool:
        """Whether `name` is one of the categories (not an alias)."""
        return normalise_name(name) in {normalise_name(c.name) for c in self.categories}

    def part_names(self) -> frozenset[str]:
        """The part names of the categories that have more than one part, lower case:
        what a part prompt names ("handle", "ear cups")."""
        return frozenset(
            part.lower() for c in self.categories if len(c.parts) > 1 for part in c.parts
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and strings (what a weights file read with weights_only holds)."""
        return {
            "categories": [
                {"name": c.name, "aliases": list(c.aliases), "parts": list(c.parts)}
                for c in self.categories
            ]
        }

    @classmethod
    def from_dict(cls, data: Any) -> Vocabulary:
        """The inverse of `to_dict`; `ValueError` when `data` is not such a record."""
        try:
            entries = data["categories"]
            categories = tuple(
                TrainedCategory(
                    name=_text(entry["name"]),
                    aliases=tuple(_text(a) for a in entry.get("aliases", ())),
                    parts=tuple(_text(p) for p in entry.get("parts", ())),
                )
                for entry in entries
            )
        except (KeyError, TypeError, AttributeError) as error:
            problem = f"{type(error).__name__}: {error}"
            raise ValueError(f"not a vocabulary record ({problem})") from error
        return cls(categories)

    @classmethod
    def of_library(cls, library: ObjectLibrary, names: Iterable[str] | None = None) -> Vocabulary:
        """The categories `names` (default: all) of `library` with all their aliases and
        parts: the vocabulary an open-vocabulary backend is taken to know."""
        chosen = library.names() if names is None else list(names)
        return cls(
            tuple(
                TrainedCategory(
                    name=name,
                    aliases=tuple(library.category(name).aliases),
                    parts=tuple(library.build(name).part_names),
                )
                for name in chosen
            )
        )


def _text(value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise TypeError(f"expected a non-empty string, got {value!r}")
    return value


# The vocabulary of captions-v1 weights (the shipped `weights/embedded_vision.pt`, whose file
# has no vocabulary entry): the 23 built-in categories its training rendered, the aliases its
# captions used (`training.captions.training_aliases`: those sharing no word with a held-out
# paraphrase) and the part names of its part captions.
CAPTIONS_V1_CATEGORIES: tuple[TrainedCategory, ...] = (
    TrainedCategory("mug", ("teacup",), ("body", "handle")),
    TrainedCategory("soup can", (), ("body",)),
    TrainedCategory(
        "potted meat can",
        ("meat can", "spam", "spam can", "potted meat", "tin of meat"),
        ("body", "lid"),
    ),
    TrainedCategory("mustard bottle", (), ("body", "cap")),
    TrainedCategory("water bottle", (), ("body", "cap")),
    TrainedCategory("sugar box", (), ("body",)),
    TrainedCategory("cracker box", ("crackers", "cracker"), ("body",)),
    TrainedCategory(
        "jello box",
        ("jello", "jell-o box", "gelatin box", "jelly box", "pudding box"),
        ("body",),
    ),
    TrainedCategory("gum package", ("gum", "chewing gum", "gum pack", "pack of gum"), ("body",)),
    TrainedCategory("bowl", ("salad bowl", "cereal bowl"), ("body", "rim")),
    TrainedCategory("pitcher", ("pitcher base",), ("body", "handle")),
    TrainedCategory("frying pan", ("skillet", "frypan", "saucepan"), ("pan", "handle")),
    TrainedCategory("hammer", ("claw hammer", "mallet"), ("handle", "head")),
    TrainedCategory("spatula", ("turner", "fish slice", "kitchen spatula"), ("blade", "handle")),
    TrainedCategory(
        "screwdriver",
        ("flat screwdriver", "screw driver", "flathead screwdriver"),
        ("handle", "shaft"),
    ),
    TrainedCategory(
        "drill", ("cordless drill", "electric drill"), ("body", "handle", "battery", "chuck")
    ),
    TrainedCategory("dustpan", ("dust pan", "dust shovel"), ("blade", "handle")),
    TrainedCategory("banana", ("bananas",), ("body", "stem")),
    TrainedCategory("strawberry", ("strawberries", "berry"), ("body", "leaves")),
    TrainedCategory("plum", ("plums",), ("body", "stem")),
    TrainedCategory("apple", ("apples",), ("body", "stem")),
    TrainedCategory("teddy bear", ("teddy",), ("body", "head", "ears", "arms", "legs")),
    TrainedCategory(
        "headphones",
        ("headphone", "headset", "earphones", "over-ear headphones"),
        ("headband", "ear cups"),
    ),
)
CAPTIONS_V1_VOCABULARY = Vocabulary(CAPTIONS_V1_CATEGORIES)


def trained_vocabulary(backend: object) -> Vocabulary | None:
    """The vocabulary `backend` was trained on; None for an open-vocabulary backend (CLIP),
    or one that does not say (the attribute `vocabulary` is optional in the contract)."""
    vocabulary = getattr(backend, "vocabulary", None)
    return vocabulary if isinstance(vocabulary, Vocabulary) else None


def known_vocabulary(backend: object, library: ObjectLibrary) -> Vocabulary:
    """The categories `backend` knows: its trained vocabulary, else all of `library`'s."""
    return trained_vocabulary(backend) or Vocabulary.of_library(library)
