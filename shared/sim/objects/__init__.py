"""The object library: built-in categories, user catalogues, deterministic instances."""

from lensdff.shared.sim.objects.library import ObjectLibrary, default_library, normalise_name
from lensdff.shared.sim.objects.model import (
    SPLITS,
    ObjectCategory,
    ObjectLibraryError,
    ObjectModel,
    ObjectPart,
    PartSpec,
    Split,
)

__all__ = [
    "SPLITS",
    "ObjectCategory",
    "ObjectLibrary",
    "ObjectLibraryError",
    "ObjectModel",
    "ObjectPart",
    "PartSpec",
    "Split",
    "default_library",
    "normalise_name",
]
