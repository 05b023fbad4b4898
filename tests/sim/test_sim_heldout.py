"""The category split (docs/perception.md): new held-out and validation categories, and
random scenes that draw only the categories the vision model was trained on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet
import pytest
import trimesh
from lensdff.shared.sim.bullet import load_object, object_pose
from lensdff.shared.sim.config import CACHE_ENV, PLACEMENT, TABLE
from lensdff.shared.sim.objects import (
    ObjectCategory,
    ObjectLibrary,
    ObjectLibraryError,
    PartSpec,
    shapes,
)
from lensdff.shared.sim.objects.builtin import BUILTIN_CATEGORIES
from lensdff.shared.sim.objects.colours import PALETTE
from lensdff.shared.sim.objects.splits import (
    HELD_OUT_SCENE_SEEDS,
    VALIDATION_SCENE_SEEDS,
    open_set_objects,
)
from lensdff.shared.sim.scene import (
    build_world,
    configure_physics,
    direct_client,
    make_scene,
    settle,
)

LIBRARY = ObjectLibrary.builtin()

# The 23 categories the shipped vision model was trained on, in their original order.
TRAIN = [
    "mug",
    "soup can",
    "potted meat can",
    "mustard bottle",
    "water bottle",
    "sugar box",
    "cracker box",
    "jello box",
    "gum package",
    "bowl",
    "pitcher",
    "frying pan",
    "hammer",
    "spatula",
    "screwdriver",
    "drill",
    "dustpan",
    "banana",
    "strawberry",
    "plum",
    "apple",
    "teddy bear",
    "headphones",
]

# New category -> (split, parts).
NEW = {
    "tumbler": ("held_out", ("body",)),
    "spray bottle": ("held_out", ("body", "sprayer", "trigger", "nozzle")),
    "tape roll": ("held_out", ("tape", "core")),
    "toy car": ("held_out", ("body", "windows", "wheels")),
    "kettle": ("held_out", ("body", "lid", "handle", "spout")),
    "flashlight": ("held_out", ("body", "head", "lens", "button")),
    "sponge": ("held_out", ("body", "scourer")),
    "remote control": ("held_out", ("body", "buttons", "power button")),
    "jar": ("validation", ("body", "lid")),
    "rubber duck": ("validation", ("body", "head", "beak", "eyes")),
    "stapler": ("validation", ("base plate", "arm", "magazine")),
    "candle": ("validation", ("body", "wick")),
}


def test_existing_categories_keep_their_order_and_are_the_train_split():
    assert LIBRARY.names()[: len(TRAIN)] == TRAIN
    assert LIBRARY.names(split="train") == TRAIN
    assert all(LIBRARY.category(name).split == "train" for name in TRAIN)


def test_the_split_lists_every_new_category_in_library_order():
    held_out = [name for name, (split, _) in NEW.items() if split == "held_out"]
    validation = [name for name, (split, _) in NEW.items() if split == "validation"]
    assert LIBRARY.names(split="held_out") == held_out and len(held_out) >= 8
    assert LIBRARY.names(split="validation") == validation and len(validation) >= 4
    assert LIBRARY.names(split=("validation", "held_out")) == list(NEW)
    assert LIBRARY.names() == TRAIN + list(NEW)
    assert LIBRARY.names(split="user") == []
    with pytest.raises(ObjectLibraryError, match="unknown split"):
        LIBRARY.names(split="test")  # type: ignore[arg-type]


def test_a_category_with_an_unknown_split_is_refused():
    with pytest.raises(ObjectLibraryError, match="split must be one of"):
        ObjectCategory(
            name="thing",
            aliases=(),
            description="",
            colours=("red",),
            nominal_mass_kg=0.1,
            friction=0.5,
            build=lambda _d: [],
            split="test",  # type: ignore[arg-type]
        )


@pytest.mark.parametrize("name", sorted(NEW))
def test_every_new_category_builds_with_its_split_parts_mass_and_a_hand_sized_shape(name):
    split, parts = NEW[name]
    category = LIBRARY.category(name)
    assert category.split == split and category.source == "builtin"
    assert set(category.colours) <= set(PALETTE) and len(category.colours) >= 3
    assert category.dimensions_m and all(lo < hi for lo, hi in category.dimensions_m.values())
    seen = set()
    for seed in range(6):
        model = LIBRARY.build(name, seed)
        assert model.part_names == parts
        low, high = model.bounds_m
        assert abs(low[2]) < 1e-9 and np.allclose((low[:2] + high[:2]) / 2, 0.0, atol=1e-9)
        extents = model.extents_m
        assert 0.015 <= extents.max() <= 0.30, extents  # human-scale, like the table scenes
        assert extents.min() <= 0.12 or "handle" in parts, extents  # a hand closes around it
        assert 0.5 * category.nominal_mass_kg <= model.mass_kg <= 1.6 * category.nominal_mass_kg
        assert 0.01 <= model.mass_kg <= 1.5
        for _, piece in model.pieces():
            assert piece.is_watertight and piece.is_convex and piece.volume > 0
        assert model.caption.endswith(f" {name}") and model.colour_word in category.colours
        an = "an" if name[0] in "aeiou" else "a"
        for part in model.parts:
            assert part.caption == f"the {part.name} of {an} {name}"
        seen.add((tuple(np.round(extents, 4)), model.colour_word))
    assert len(seen) == 6  # the seed varies size and colour


@pytest.mark.parametrize(
    ("said", "category"),
    [
        ("drinking glass", "tumbler"),
        ("torch", "flashlight"),
        ("TV remote", "remote control"),
        ("car", "toy car"),
        ("duct_tape", "tape roll"),
        ("tea-kettle", "kettle"),
        ("rubber ducky", "rubber duck"),
        ("jam jar", "jar"),
    ],
)
def test_new_aliases_resolve(said, category):
    assert LIBRARY.resolve(said) == category
    assert LIBRARY.resolve("cup") == "mug"  # an old alias keeps its category


@pytest.mark.parametrize("name", sorted(NEW))
def test_every_new_category_settles_where_it_was_put_in_a_one_object_scene(name):
    for seed in (0, 1):
        scene = make_scene(seed, [name])
        (item,) = scene.objects
        assert item.category == name
        T = item.T_world_object
        tilt_deg = np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0)))
        assert tilt_deg < 5.0, (name, seed, tilt_deg)  # it rests in its canonical pose
        assert -0.003 < T[2, 3] - TABLE.top_z_m < PLACEMENT.drop_height_m + 0.001
        with direct_client() as client_id:
            world = build_world(scene, client_id, visual=False)
            settle(world, max_s=1.0)
            again = object_pose(world.objects[item.name])
        assert np.linalg.norm(again[:3, 3] - T[:3, 3]) < 0.003, name
        assert np.allclose(again[:3, :3], T[:3, :3], atol=0.02), name


def test_new_categories_rest_still_when_dropped_on_a_plane():
    """As the built-ins do (test_sim_bullet): dropped 2 mm, each stays put and upright."""
    with direct_client() as client:
        configure_physics(client)
        plane = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=client)
        pybullet.createMultiBody(0, plane, physicsClientId=client)
        loaded = []
        for index, name in enumerate(NEW):
            T = np.eye(4)
            T[:3, 3] = (0.6 * (index % 4), 0.6 * (index // 4), 0.002)
            loaded.append((name, load_object(LIBRARY.build(name, 10 + index), client, T), T))
        for _ in range(480):
            pybullet.stepSimulation(physicsClientId=client)
        for name, item, T in loaded:
            now = object_pose(item)
            assert np.linalg.norm(now[:2, 3] - T[:2, 3]) < 0.005, name
            assert np.degrees(np.arccos(np.clip(now[2, 2], -1.0, 1.0))) < 5.0, name


def test_the_tumbler_is_hollow():
    """A ray down the tumbler's axis meets the inside of its bottom, not a lid at the rim."""
    tumbler = LIBRARY.build("tumbler", 0)
    with direct_client() as client:
        loaded = load_object(tumbler, client, np.eye(4))
        top = tumbler.extents_m[2]
        hit = pybullet.rayTest([0, 0, top + 0.05], [0, 0, -0.05], physicsClientId=client)[0]
        assert hit[0] == loaded.body_id
        assert hit[3][2] == pytest.approx(0.006, abs=0.002)


@pytest.mark.parametrize("seed", range(40))
def test_random_scenes_draw_only_train_categories(seed):
    scene = make_scene(seed, None, 1 + seed % 3)
    assert all(LIBRARY.category(item.category).split == "train" for item in scene.objects)


def test_random_scenes_are_those_of_the_library_before_the_split():
    """The library of the 23 train categories alone draws the very same scenes."""
    before = ObjectLibrary(c for c in BUILTIN_CATEGORIES if c.split == "train")
    for seed, n in ((0, 3), (7, 2), (33, 1)):
        a, b = make_scene(seed, None, n), make_scene(seed, None, n, library=before)
        assert a.scene_id == b.scene_id
        for x, y in zip(a.objects, b.objects, strict=True):
            assert (x.name, x.category, x.seed) == (y.name, y.category, y.seed)
            assert x.mass_kg == y.mass_kg
            assert np.array_equal(x.T_world_object, y.T_world_object)


def _box_category(name: str, split: str) -> ObjectCategory:
    box = shapes.box((0.05, 0.05, 0.05), (0, 0, 0.025))
    return ObjectCategory(
        name=name,
        aliases=(),
        description="a test box",
        colours=("red",),
        nominal_mass_kg=0.1,
        friction=0.5,
        build=lambda _d: [PartSpec("body", [box])],
        split=split,  # type: ignore[arg-type]
    )


def test_random_scenes_skip_user_categories_unless_they_are_train():
    library = ObjectLibrary(BUILTIN_CATEGORIES)
    library.add(_box_category("user box", "user"))
    for seed in range(8):
        scene = make_scene(seed, None, 3, library=library)
        assert "user box" not in {item.category for item in scene.objects}
    assert make_scene(3, ["user box", "kettle"], library=library).objects[0].category == "user box"
    only_train = ObjectLibrary([_box_category("train box", "train")])
    assert make_scene(0, None, 1, library=only_train).objects[0].category == "train box"


@pytest.fixture
def catalogue(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    trimesh.creation.box([0.05, 0.03, 0.02]).export(tmp_path / "block.stl")
    return tmp_path


def test_user_catalogue_categories_are_split_user_unless_the_catalogue_says(catalogue):
    (catalogue / "catalogue.toml").write_text(
        '[[object]]\nname = "block a"\nmesh = "block.stl"\nmass_kg = 0.1\nfriction = 0.5\n'
        '[[object]]\nname = "block b"\nmesh = "block.stl"\nmass_kg = 0.1\nfriction = 0.5\n'
        'split = "validation"\n'
    )
    library = ObjectLibrary.builtin()
    library.load_catalogue(catalogue)
    assert library.category("block a").split == "user"
    assert library.category("block b").split == "validation"
    assert library.names(split="user") == ["block a"]
    assert library.names(split="validation")[-1] == "block b"


def test_a_catalogue_with_a_bad_split_names_the_file(catalogue):
    (catalogue / "catalogue.toml").write_text(
        '[[object]]\nname = "block"\nmesh = "block.stl"\nmass_kg = 0.1\nfriction = 0.5\n'
        'split = "testing"\n'
    )
    with pytest.raises(ObjectLibraryError, match="split must be one of") as caught:
        ObjectLibrary.builtin().load_catalogue(catalogue)
    assert "catalogue.toml" in str(caught.value)


@pytest.mark.parametrize(
    ("seeds", "split"), [(VALIDATION_SCENE_SEEDS, "validation"), (HELD_OUT_SCENE_SEEDS, "held_out")]
)
def test_open_set_scenes_hold_one_new_object_among_train_ones(seeds, split):
    assert min(seeds) > 30_000 and max(seeds) < 100_000
    members = LIBRARY.names(split=split)
    firsts = []
    for seed in list(seeds)[: len(members)]:
        objects = open_set_objects(seed, split)
        assert objects == open_set_objects(seed, split)  # deterministic
        assert len(objects) == 3 == len(set(objects))
        assert LIBRARY.category(objects[0]).split == split
        assert all(LIBRARY.category(name).split == "train" for name in objects[1:])
        firsts.append(objects[0])
    assert sorted(firsts) == sorted(members)  # each in turn
    seed = seeds[0]
    scene = make_scene(seed, open_set_objects(seed, split))
    assert [item.category for item in scene.objects] == open_set_objects(seed, split)
