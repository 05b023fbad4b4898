"""The built-in object library: categories, names, parts, sizes, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lensdff.shared.sim.objects import ObjectLibrary, ObjectLibraryError
from lensdff.shared.sim.objects.colours import PALETTE

LIBRARY = ObjectLibrary.builtin()

REQUIRED = [
    "mug",
    "soup can",
    "potted meat can",
    "mustard bottle",
    "sugar box",
    "cracker box",
    "jello box",
    "gum package",
    "bowl",
    "hammer",
    "spatula",
    "screwdriver",
    "drill",
    "banana",
    "strawberry",
    "plum",
    "teddy bear",
    "dustpan",
    "headphones",
]

# Parts a grasp primitive aims at, by category.
GRASP_PARTS = {
    "mug": {"body", "handle"},
    "pitcher": {"body", "handle"},
    "hammer": {"head", "handle"},
    "spatula": {"blade", "handle"},
    "screwdriver": {"handle", "shaft"},
    "drill": {"body", "handle"},
    "dustpan": {"blade", "handle"},
    "frying pan": {"pan", "handle"},
    "headphones": {"headband", "ear cups"},
}


def test_library_has_the_categories_users_ask_for():
    names = LIBRARY.names()
    assert len(names) >= 20
    for name in REQUIRED:
        assert name in names


@pytest.mark.parametrize(
    ("said", "category"),
    [
        ("cup", "mug"),
        ("Coffee Mug", "mug"),
        ("soup", "soup can"),
        ("soup_can", "soup can"),
        ("  power   drill ", "drill"),
        ("spam", "potted meat can"),
        ("teddy", "teddy bear"),
        ("dust-pan", "dustpan"),
        ("jello", "jello box"),
    ],
)
def test_aliases_and_spellings_resolve(said, category):
    assert LIBRARY.resolve(said) == category
    assert said in LIBRARY


def test_unknown_object_is_a_typed_value_error_listing_known_names():
    with pytest.raises(ObjectLibraryError) as caught:
        LIBRARY.build("spaceship")
    assert isinstance(caught.value, ValueError)
    assert "spaceship" in str(caught.value) and "mug" in str(caught.value)
    assert caught.value.code == "bad_request"


@pytest.mark.parametrize("category", sorted(GRASP_PARTS))
def test_grasp_relevant_parts_are_named(category):
    model = LIBRARY.build(category, 0)
    assert GRASP_PARTS[category] <= set(model.part_names)
    handle = "handle" if "handle" in model.part_names else model.part_names[0]
    assert model.part(handle).caption.startswith(f"the {handle} of ")


def test_mug_caption_and_part_captions_read_naturally():
    model = LIBRARY.build("mug", 0)
    assert (
        model.caption
        == f"{'an' if model.colour_word[0] in 'aeiou' else 'a'} {model.colour_word} mug"
    )
    assert model.part("handle").caption == "the handle of a mug"
    assert model.colour_word in PALETTE


def test_soup_can_has_a_real_soup_can_size_and_mass():
    for seed in range(8):
        can = LIBRARY.build("soup can", seed)
        diameter, _, height = can.extents_m
        assert 0.062 <= diameter <= 0.070
        assert 0.095 <= height <= 0.106
        assert 0.30 <= can.mass_kg <= 0.40


def test_seed_varies_size_or_colour_and_same_seed_repeats():
    fresh = ObjectLibrary.builtin()
    a, b = LIBRARY.build("mug", 5), fresh.build("mug", 5)
    assert a.colour_rgb == b.colour_rgb and a.mass_kg == b.mass_kg
    for pa, pb in zip(a.pieces(), b.pieces(), strict=True):
        assert np.array_equal(pa[1].vertices, pb[1].vertices)
    variants = {
        (tuple(np.round(LIBRARY.build("mug", s).extents_m, 4)), LIBRARY.build("mug", s).colour_word)
        for s in range(6)
    }
    assert len(variants) == 6


@settings(max_examples=30, deadline=None)
@given(category=st.sampled_from(LIBRARY.names()), seed=st.integers(0, 2**31 - 1))
def test_every_instance_is_convex_pieces_resting_at_z0(category, seed):
    model = LIBRARY.build(category, seed)
    low, high = model.bounds_m
    assert abs(low[2]) < 1e-9  # base on z = 0
    assert np.allclose((low[:2] + high[:2]) / 2, 0.0, atol=1e-9)  # bbox centred on z axis
    assert 0.015 <= model.extents_m.max() <= 0.40  # graspable by a human-sized hand
    assert 0.01 <= model.mass_kg <= 1.5
    assert 0.1 <= model.friction <= 1.5
    for _, piece in model.pieces():
        assert piece.is_watertight and piece.is_convex and piece.volume > 0
    masses = model.piece_masses_kg()
    assert np.isclose(masses.sum(), model.mass_kg) and (masses > 0).all()
    assert model.caption and all(part.caption for part in model.parts)
