"""Validation and held-out scenes: which seeds, and which objects they hold (docs/perception.md).

A category's split is recorded on the category (`ObjectCategory.split`); random scenes
(`make_scene(seed, None, n)`) draw only "train" categories. The open-set scenes here put
one category of another split among `train` ones, so that the new object stands among
objects the vision model knows.
"""

from __future__ import annotations

import zlib

import numpy as np
from lensdff.shared.sim.objects.library import ObjectLibrary, default_library
from lensdff.shared.sim.objects.model import ObjectLibraryError, Split

# Scene seeds of the open-set scenes: below the training seeds (100000+) and apart from the
# benchmark's (1-30 perception, 1000+ demo scenes, 2000+ test scenes).
VALIDATION_SCENE_SEEDS = range(40_000, 40_100)  # for tuning thresholds and rules
HELD_OUT_SCENE_SEEDS = range(50_000, 50_200)  # for reporting only


def open_set_objects(
    seed: int, split: Split, n_objects: int = 3, *, library: ObjectLibrary | None = None
) -> list[str]:
    """The objects of an open-set scene: one `split` category, then `n_objects - 1` "train" ones.

    The split's categories take turns by seed (seed modulo their number); the train
    categories are distinct and drawn by the seed. Pass the list to `make_scene(seed, ...)`.
    """
    library = library or default_library()
    members = library.names(split=split)
    if not members:
        raise ObjectLibraryError(f"the library has no {split!r} categories")
    train = library.names(split="train")
    if not 1 <= n_objects <= len(train) + 1:
        raise ObjectLibraryError(f"n_objects must be 1..{len(train) + 1}, got {n_objects}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(split.encode())])
    picks = rng.permutation(len(train))[: n_objects - 1]
    return [members[int(seed) % len(members)]] + [train[int(i)] for i in picks]
