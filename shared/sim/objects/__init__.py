"""The object library: built-in categories, user catalogues, deterministic instances."""

from lensdff.shared.sim.objects.library import ObjectLibrary, default_library, normalise_name
from lensdff.shared.sim.objects.model import (
    ObjectCategory,
    ObjectLibraryError,
    ObjectModel,
    ObjectPart,
    PartSpec,
)

__all__ = [
    "ObjectCategory",
    "ObjectLibrary",
    "ObjectLibraryError",
    "ObjectModel",
    "ObjectPart",
    "PartSpec",
    "default_library",
    "normalise_name",
]
