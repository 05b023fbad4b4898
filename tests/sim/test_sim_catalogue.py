"""User catalogues: good ones load into the library, bad ones say which file and what is wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from lensdff.shared.sim.config import CACHE_ENV, CATALOGUES_ENV
from lensdff.shared.sim.objects import ObjectLibrary, ObjectLibraryError
from lensdff.shared.sim.objects import library as library_module

URDF = """<robot name="lamp">
  <material name="blue"><color rgba="0 0 1 1"/></material>
  <link name="base">
    <visual><geometry><mesh filename="block.stl"/></geometry><material name="blue"/></visual>
    <collision><geometry><mesh filename="block.stl"/></geometry></collision>
  </link>
  <link name="stick">
    <visual><origin xyz="0 0 0.06"/><geometry><cylinder radius="0.008" length="0.1"/></geometry>
      <material name="red"><color rgba="1 0 0 1"/></material></visual>
  </link>
  <joint name="weld" type="{joint}"><parent link="base"/><child link="stick"/>
    <origin xyz="0.01 0 0"/></joint>
</robot>
"""

GOOD = """
[[object]]
name = "toy block"
aliases = ["block", "cube toy"]
mesh = "block_mm.obj"
mass_kg = 0.2
friction = 0.7
scale = 0.001
colour = "orange"

[[object]]
name = "desk lamp"
mesh = "lamp.urdf"
mass_kg = 0.3
friction = 0.5

[[object]]
name = "brush"
mass_kg = 0.15
friction = 0.6
colour = [10, 200, 30]
caption = "a green scrubbing brush"

[[object.parts]]
name = "head"
mesh = "block.stl"
colour = "silver"
relative_density = 2.0

[[object.parts]]
name = "handle"
mesh = "rod.stl"
caption = "the grip of the brush"
"""


def write_meshes(folder: Path) -> None:
    trimesh.creation.box([50, 30, 20]).export(folder / "block_mm.obj")  # millimetres
    trimesh.creation.box([0.05, 0.03, 0.02]).export(folder / "block.stl")
    rod = trimesh.creation.cylinder(0.01, 0.1)
    rod.apply_translation([0.04, 0, 0.06])
    rod.export(folder / "rod.stl")
    (folder / "lamp.urdf").write_text(URDF.format(joint="fixed"))


@pytest.fixture
def folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    write_meshes(tmp_path)
    return tmp_path


def inside_convex(piece: trimesh.Trimesh, points: np.ndarray) -> bool:
    offsets = np.einsum("ij,ij->i", piece.face_normals, piece.triangles[:, 0])
    return bool(np.all(points @ piece.face_normals.T - offsets < 0))


def load(folder: Path, text: str) -> ObjectLibrary:
    (folder / "catalogue.toml").write_text(text)
    library = ObjectLibrary.builtin()
    library.load_catalogue(folder)
    return library


def test_good_catalogue_adds_objects_with_parts_colours_and_captions(folder):
    library = load(folder, GOOD)
    block = library.build("block")
    assert block.category == "toy block" and block.caption == "an orange toy block"
    assert np.allclose(block.extents_m, [0.05, 0.03, 0.02])  # scaled from millimetres
    assert block.mass_kg == pytest.approx(0.2) and block.friction == 0.7

    lamp = library.build("desk lamp")
    assert lamp.part_names == ("base", "stick")
    assert lamp.part("base").colour_rgb == (0, 0, 255)  # the URDF's materials
    assert lamp.part("stick").colour_word == "red"
    assert lamp.caption == "a blue desk lamp"
    assert lamp.extents_m[2] == pytest.approx(0.02 / 2 + 0.06 + 0.05, abs=1e-6)

    brush = library.build("brush")
    assert brush.caption == "a green scrubbing brush"
    assert brush.part("handle").caption == "the grip of the brush"
    assert brush.part("handle").colour_rgb == (10, 200, 30)
    assert brush.part("head").colour_word == "silver"
    head_mass = brush.piece_masses_kg()[0]
    assert head_mass > 0.5 * brush.mass_kg  # denser and bigger than the handle


def test_user_objects_are_placed_in_scenes_like_builtins(folder):
    from lensdff.shared.sim.scene import make_scene

    library = load(folder, GOOD)
    scene = make_scene(1, ["block", "brush", "mug"], library=library)
    assert [item.category for item in scene.objects] == ["toy block", "brush", "mug"]


def test_a_non_convex_mesh_is_decomposed_into_convex_pieces(folder):
    """An L-shaped prism: its hull would fill the corner, so V-HACD splits it (and caches)."""
    corners = np.array([(0, 0), (3, 0), (3, 1), (1, 1), (1, 3), (0, 3)], float) * 0.02
    n = len(corners)
    vertices = np.vstack([np.c_[corners, np.zeros(n)], np.c_[corners, np.full(n, 0.02)]])
    cap = [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)]
    faces = [(a + n, b + n, c + n) for a, b, c in cap] + [(c, b, a) for a, b, c in cap]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, j + n), (i, j + n, i + n)]
    mesh = trimesh.Trimesh(vertices, faces)
    mesh.fix_normals()
    mesh.export(folder / "bracket.obj")
    library = load(
        folder,
        '[[object]]\nname = "bracket"\nmesh = "bracket.obj"\nmass_kg = 0.1\nfriction = 0.5\n',
    )
    pieces = [piece for _, piece in library.build("bracket").pieces()]
    assert len(pieces) >= 2
    inner_corner = np.array([[0.04, 0.04, 0.01]])  # outside the L, inside its hull
    assert not any(inside_convex(piece, inner_corner) for piece in pieces)
    assert list((folder / "cache" / "vhacd").glob("*.obj"))


def test_environment_variable_adds_catalogues_to_the_default_library(folder, monkeypatch):
    (folder / "catalogue.toml").write_text(GOOD)
    monkeypatch.setenv(CATALOGUES_ENV, str(folder))
    monkeypatch.setattr(library_module, "_default", None)
    assert "toy block" in library_module.default_library()


X = '[[object]]\nname = "x"\nmesh = "block.stl"\nmass_kg = 1\nfriction = 0.5\n'  # valid

BAD = {
    "syntax": ("[[object]\nname = 'x'", "not valid TOML"),
    "no objects": ("title = 'x'", "unknown top-level key"),
    "missing mass": ('[[object]]\nname = "x"\nmesh = "block.stl"\nfriction = 0.5', "mass_kg"),
    "negative mass": (
        '[[object]]\nname = "x"\nmesh = "block.stl"\nmass_kg = -1\nfriction = 0.5',
        "mass_kg must be in (0",
    ),
    "string friction": (
        '[[object]]\nname = "x"\nmesh = "block.stl"\nmass_kg = 1\nfriction = "high"',
        "friction must be",
    ),
    "american spelling": (
        '[[object]]\nname = "x"\nmesh = "block.stl"\nmass_kg = 1\nfriction = 0.5\ncolor = "red"',
        "spelt 'colour'",
    ),
    "unknown colour": (
        X + 'colour = "mauve-ish"',
        "unknown colour",
    ),
    "missing mesh file": (
        '[[object]]\nname = "x"\nmesh = "nope.obj"\nmass_kg = 1\nfriction = 0.5',
        "not found",
    ),
    "wrong format": (
        '[[object]]\nname = "x"\nmesh = "catalogue.toml"\nmass_kg = 1\nfriction = 0.5',
        ".obj, .stl or .urdf",
    ),
    "mesh and parts": (
        '[[object]]\nname = "x"\nmesh = "block.stl"\nmass_kg = 1\nfriction = 0.5\n'
        '[[object.parts]]\nname = "a"\nmesh = "block.stl"',
        "either `mesh` or `parts`",
    ),
    "millimetres without scale": (
        '[[object]]\nname = "x"\nmesh = "block_mm.obj"\nmass_kg = 1\nfriction = 0.5',
        "set `scale`",
    ),
    "reserved name": (
        '[[object]]\nname = "table"\nmesh = "block.stl"\nmass_kg = 1\nfriction = 0.5',
        "reserved",
    ),
    "alias clash with a built-in": (
        X.replace('"x"', '"beaker"') + 'aliases = ["cup"]',
        "already belongs to 'mug'",
    ),
    "defined twice": (
        '[[object]]\nname = "x"\nmesh = "block.stl"\nmass_kg = 1\nfriction = 0.5\n' * 2,
        "defined twice",
    ),
    "bad collision mode": (
        X + 'collision = "exact"',
        "collision must be one of",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_catalogue_names_the_file_and_the_problem(folder, case):
    text, expected = BAD[case]
    with pytest.raises(ObjectLibraryError) as caught:
        load(folder, text)
    assert isinstance(caught.value, ValueError)
    assert expected in str(caught.value)
    assert caught.value.path is not None and caught.value.path.name in str(caught.value)


@pytest.mark.parametrize(
    ("filename", "content", "expected"),
    [
        ("broken.obj", b"this is not a mesh at all\n", "no triangles"),
        ("broken.stl", bytes(range(256)) * 3, "no triangles"),
        ("broken.obj", b"", "no triangles"),
        ("broken.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n", "flat"),
    ],
)
def test_bad_mesh_file_is_named(folder, filename, content, expected):
    (folder / filename).write_bytes(content)
    with pytest.raises(ObjectLibraryError) as caught:
        load(folder, f'[[object]]\nname = "x"\nmesh = "{filename}"\nmass_kg = 1\nfriction = 0.5')
    assert expected in str(caught.value)
    assert filename in str(caught.value)


def test_articulated_urdf_is_refused(folder):
    (folder / "lamp.urdf").write_text(URDF.format(joint="revolute"))
    with pytest.raises(ObjectLibraryError, match="fixed joints only") as caught:
        load(folder, '[[object]]\nname = "x"\nmesh = "lamp.urdf"\nmass_kg = 1\nfriction = 0.5')
    assert "lamp.urdf" in str(caught.value)


@pytest.mark.parametrize(
    ("good", "bad", "expected"),
    [
        ('radius="0.008"', 'radius="thin"', "<cylinder radius='thin'> must be 1 finite number"),
        ('length="0.1"', 'length="nan"', "<cylinder length='nan'> must be 1 finite number"),
        ('<origin xyz="0 0 0.06"/>', '<origin xyz="0 0.06"/>', "<origin xyz='0 0.06'> must be 3"),
        ('rgba="1 0 0 1"', 'rgba="red"', "<color rgba='red'> must be 4 finite numbers"),
        (
            '<cylinder radius="0.008" length="0.1"/>',
            '<box size="0.01 0.02"/>',
            "<box size='0.01 0.02'> must be 3 finite numbers",
        ),
    ],
)
def test_bad_urdf_number_names_the_attribute(folder, good, bad, expected):
    assert good in URDF
    (folder / "lamp.urdf").write_text(URDF.replace(good, bad).format(joint="fixed"))
    with pytest.raises(ObjectLibraryError) as caught:
        load(folder, '[[object]]\nname = "x"\nmesh = "lamp.urdf"\nmass_kg = 1\nfriction = 0.5')
    assert expected in str(caught.value)
    assert "lamp.urdf" in str(caught.value)


def test_a_failed_catalogue_adds_nothing(folder):
    library = ObjectLibrary.builtin()
    before = library.names()
    (folder / "catalogue.toml").write_text(GOOD + BAD["negative mass"][0])
    with pytest.raises(ObjectLibraryError):
        library.load_catalogue(folder)
    assert library.names() == before


def test_missing_catalogue_is_reported(tmp_path):
    with pytest.raises(ObjectLibraryError, match="no such catalogue"):
        ObjectLibrary.builtin().load_catalogue(tmp_path / "nowhere")
