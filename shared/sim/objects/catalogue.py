"""User objects: a folder of OBJ/STL/URDF meshes and a `catalogue.toml` that describes them.

    [[object]]
    name = "toy boat"               # what users call it; unique in the library
    aliases = ["boat", "model boat"]  # optional
    mesh = "boat.obj"               # OBJ, STL or URDF, relative to the catalogue file
    mass_kg = 0.2
    friction = 0.6                  # lateral (Coulomb) coefficient
    scale = 0.001                   # optional: mesh units -> metres; number or [sx, sy, sz]
    rotation_deg = [90, 0, 0]       # optional: xyz Euler turn into z-up (here: a y-up mesh)
    colour = "red"                  # optional: a colour word or [r, g, b] in 0..255
    caption = "a red toy boat"      # optional: default "a <colour> <name>"
    collision = "auto"              # optional: auto | convex | pieces | vhacd
    split = "user"                  # optional: user | train | validation | held_out

    [[object.parts]]                # optional, instead of `mesh`: named parts
    name = "handle"
    mesh = "boat_handle.stl"
    colour = "black"                # optional: default the object's colour
    caption = "the handle of a toy boat"
    relative_density = 1.0
    collision = "convex"

A URDF's links become the object's parts (fixed joints only; the link name is the part name,
its `<material>` colour the part colour unless the catalogue gives one).

`collision` says how a mesh becomes convex pieces (PyBullet collides each piece by its hull):
`convex` takes the hull; `pieces` takes each connected component's hull (a mesh already
decomposed, e.g. by V-HACD or CoACD); `vhacd` decomposes it with PyBullet's V-HACD (cached);
`auto` picks `convex` for a convex mesh, `pieces` for a set of convex components, else `vhacd`.

`split` (docs/perception.md): a user's objects are `user` unless the catalogue says otherwise;
the shipped vision model never saw them, and random scenes draw only `train` categories.

Every problem raises `ObjectLibraryError` naming the file, the object and what is wrong.
"""

from __future__ import annotations

import contextlib
import difflib
import hashlib
import logging
import os
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np
import pybullet
import trimesh
from lensdff.shared.sim.config import (
    CACHE_ENV,
    CATALOGUE_FILENAME,
    CONVEX_VOLUME_TOLERANCE,
    DEFAULT_CACHE_DIR,
    MESH_MAX_EXTENT_M,
    MESH_MIN_EXTENT_M,
    MESH_MIN_VOLUME_M3,
    TABLE,
    VHACD_PARAMETERS,
)
from lensdff.shared.sim.objects import shapes
from lensdff.shared.sim.objects.colours import PALETTE, nearest_colour_word
from lensdff.shared.sim.objects.model import (
    RGB,
    SPLITS,
    ObjectCategory,
    ObjectLibraryError,
    PartSpec,
    Split,
)
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".stl")
URDF_SUFFIX = ".urdf"
COLLISION_MODES = ("auto", "convex", "pieces", "vhacd")
NAME_MAX_LENGTH = 100  # leaves room for the " 2" a scene adds to a repeated name

OBJECT_FIELDS = {
    "name": (str,),
    "aliases": (list,),
    "description": (str,),
    "mesh": (str,),
    "parts": (list,),
    "mass_kg": (int, float),
    "friction": (int, float),
    "scale": (int, float, list),
    "rotation_deg": (list,),
    "colour": (str, list),
    "caption": (str,),
    "collision": (str,),
    "split": (str,),
}
PART_FIELDS = {
    "name": (str,),
    "mesh": (str,),
    "colour": (str, list),
    "caption": (str,),
    "relative_density": (int, float),
    "collision": (str,),
}
REQUIRED_OBJECT_FIELDS = ("name", "mass_kg", "friction")
REQUIRED_PART_FIELDS = ("name", "mesh")


def cache_dir() -> Path:
    """Where V-HACD decompositions are kept (`LENSDFF_SIM_CACHE`, else ~/.cache/lensdff/sim)."""
    return Path(os.environ.get(CACHE_ENV, DEFAULT_CACHE_DIR)).expanduser()


def read_catalogue(path: str | Path) -> list[ObjectCategory]:
    """The categories a catalogue defines (a folder holding `catalogue.toml`, or the file)."""
    catalogue = Path(path).expanduser()
    if catalogue.is_dir():
        catalogue = catalogue / CATALOGUE_FILENAME
    if not catalogue.is_file():
        raise ObjectLibraryError("no such catalogue file", path=catalogue)
    try:
        document = tomllib.loads(catalogue.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise ObjectLibraryError(f"not valid TOML: {error}", path=catalogue) from None
    except (OSError, UnicodeDecodeError) as error:
        raise ObjectLibraryError(f"cannot read the catalogue: {error}", path=catalogue) from None
    unknown = set(document) - {"object"}
    if unknown:
        raise ObjectLibraryError(
            f"unknown top-level key(s) {sorted(unknown)}; objects go in [[object]] tables",
            path=catalogue,
        )
    entries = document.get("object")
    if not isinstance(entries, list) or not entries:
        raise ObjectLibraryError("no [[object]] entries", path=catalogue)
    categories, seen = [], set()
    for index, entry in enumerate(entries):
        category = _read_object(entry, index, catalogue)
        if category.name in seen:
            raise ObjectLibraryError(f"object {category.name!r} is defined twice", path=catalogue)
        seen.add(category.name)
        categories.append(category)
    return categories


# ---- fields --------------------------------------------------------------------------------
def _check_fields(
    entry: Any,
    allowed: Mapping[str, tuple[type, ...]],
    required: tuple[str, ...],
    where: str,
    catalogue: Path,
) -> None:
    if not isinstance(entry, dict):
        raise ObjectLibraryError(
            f"{where} must be a table, got {type(entry).__name__}", path=catalogue
        )
    for key, value in entry.items():
        if key not in allowed:
            close = difflib.get_close_matches(key, list(allowed), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            if key == "color" and "colour" in allowed:
                hint = " (spelt 'colour' here)"
            raise ObjectLibraryError(
                f"{where}: unknown field {key!r}{hint}; fields: {', '.join(allowed)}",
                path=catalogue,
            )
        if isinstance(value, bool) or not isinstance(value, allowed[key]):
            kinds = " or ".join(t.__name__ for t in allowed[key])
            raise ObjectLibraryError(
                f"{where}: {key} must be {kinds}, got {value!r}", path=catalogue
            )
    for key in required:
        if key not in entry:
            raise ObjectLibraryError(f"{where}: missing required field {key!r}", path=catalogue)


def _positive(entry: dict[str, Any], key: str, where: str, catalogue: Path, limit: float) -> float:
    value = float(entry[key])
    if not (0.0 < value <= limit) or not np.isfinite(value):
        raise ObjectLibraryError(
            f"{where}: {key} must be in (0, {limit}], got {entry[key]!r}", path=catalogue
        )
    return value


def _colour(value: Any, where: str, catalogue: Path) -> tuple[str, RGB]:
    """(colour word, RGB) of a colour field: a palette word or [r, g, b] in 0..255."""
    if isinstance(value, str):
        word = value.strip().lower()
        if word not in PALETTE:
            raise ObjectLibraryError(
                f"{where}: unknown colour {value!r}; use one of {', '.join(PALETTE)} or [r, g, b]",
                path=catalogue,
            )
        return word, PALETTE[word]
    if (
        len(value) != 3
        or not all(isinstance(c, int) and not isinstance(c, bool) for c in value)
        or not all(0 <= c <= 255 for c in value)
    ):
        raise ObjectLibraryError(
            f"{where}: colour must be a word or three integers 0..255, got {value!r}",
            path=catalogue,
        )
    rgb = (int(value[0]), int(value[1]), int(value[2]))
    return nearest_colour_word(rgb), rgb


def _transform(entry: dict[str, Any], where: str, catalogue: Path) -> np.ndarray:
    """The (4, 4) scale-and-turn from mesh coordinates to the object frame (metres)."""
    scale = entry.get("scale", 1.0)
    factors = np.array(scale if isinstance(scale, list) else [scale] * 3, dtype=object)
    if len(factors) != 3 or not all(
        isinstance(f, int | float) and not isinstance(f, bool) and f > 0 for f in factors
    ):
        raise ObjectLibraryError(
            f"{where}: scale must be a positive number or three, got {scale!r}", path=catalogue
        )
    rotation = entry.get("rotation_deg", [0.0, 0.0, 0.0])
    if len(rotation) != 3 or not all(
        isinstance(a, int | float) and not isinstance(a, bool) for a in rotation
    ):
        raise ObjectLibraryError(
            f"{where}: rotation_deg must be three angles [rx, ry, rz], got {rotation!r}",
            path=catalogue,
        )
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rotation, degrees=True).as_matrix() @ np.diag(
        factors.astype(float)
    )
    return T


def _read_object(entry: Any, index: int, catalogue: Path) -> ObjectCategory:
    where = f"object #{index + 1}"
    _check_fields(entry, OBJECT_FIELDS, REQUIRED_OBJECT_FIELDS, where, catalogue)
    name = entry["name"].strip()
    where = f"object {name!r}"
    if not name or len(name) > NAME_MAX_LENGTH:
        raise ObjectLibraryError(
            f"{where}: name must be 1..{NAME_MAX_LENGTH} characters", path=catalogue
        )
    if name.lower() == TABLE.name:
        raise ObjectLibraryError(
            f"{where}: {TABLE.name!r} is reserved for the table", path=catalogue
        )
    aliases = entry.get("aliases", [])
    if not all(isinstance(a, str) and a.strip() for a in aliases):
        raise ObjectLibraryError(f"{where}: aliases must be non-empty strings", path=catalogue)
    mass_kg = _positive(entry, "mass_kg", where, catalogue, 100.0)
    friction = _positive(entry, "friction", where, catalogue, 10.0)
    if ("mesh" in entry) == ("parts" in entry):
        raise ObjectLibraryError(
            f"{where}: give either `mesh` or `parts` (a list of [[object.parts]])", path=catalogue
        )
    colour_word, colour_rgb = _colour(entry.get("colour", "grey"), where, catalogue)
    split = _split(entry, where, catalogue)
    T_object_mesh = _transform(entry, where, catalogue)
    collision = _collision_mode(entry, where, catalogue)

    if "mesh" in entry:
        mesh_path = _mesh_path(entry["mesh"], where, catalogue)
        if mesh_path.suffix.lower() == URDF_SUFFIX:
            specs = _urdf_parts(
                mesh_path, T_object_mesh, collision, colour_rgb if "colour" in entry else None
            )
        else:
            pieces = _mesh_pieces(mesh_path, T_object_mesh, collision)
            specs = [PartSpec("body", pieces, colour=colour_rgb)]
    else:
        specs = [
            _read_part(part, k, where, catalogue, T_object_mesh, collision, colour_rgb)
            for k, part in enumerate(entry["parts"])
        ]
        part_names = [spec.name for spec in specs]
        if len(set(part_names)) != len(part_names):
            raise ObjectLibraryError(f"{where}: part names repeat: {part_names}", path=catalogue)
    _check_size(specs, where, catalogue)
    if "colour" not in entry and isinstance(specs[0].colour, tuple):
        colour_rgb = specs[0].colour  # a URDF's own material names the colour
        colour_word = nearest_colour_word(colour_rgb)

    caption = entry.get("caption")
    frozen_specs = list(specs)
    return ObjectCategory(
        name=name,
        aliases=tuple(a.strip() for a in aliases),
        description=entry.get("description", f"user object from {catalogue.name}"),
        colours=(colour_word,),
        nominal_mass_kg=mass_kg,
        friction=friction,
        build=lambda _dims: frozen_specs,
        caption_template=_escaped(caption) if caption else "{article} {colour} {name}",
        jitter_colours=False,
        exact_rgb=colour_rgb,
        source=str(catalogue),
        split=split,
    )


def _split(entry: dict[str, Any], where: str, catalogue: Path) -> Split:
    value = entry.get("split", "user")
    if value not in SPLITS:
        raise ObjectLibraryError(
            f"{where}: split must be one of {', '.join(SPLITS)}, got {value!r}", path=catalogue
        )
    return cast(Split, value)


def _escaped(text: str) -> str:
    return text.replace("{", "{{").replace("}", "}}")


def _collision_mode(
    entry: dict[str, Any], where: str, catalogue: Path, default: str = "auto"
) -> str:
    mode = entry.get("collision", default)
    if mode not in COLLISION_MODES:
        raise ObjectLibraryError(
            f"{where}: collision must be one of {', '.join(COLLISION_MODES)}, got {mode!r}",
            path=catalogue,
        )
    return mode


def _mesh_path(relative: str, where: str, catalogue: Path) -> Path:
    path = (catalogue.parent / relative).resolve()
    if path.suffix.lower() not in MESH_SUFFIXES + (URDF_SUFFIX,):
        raise ObjectLibraryError(
            f"{where}: mesh {relative!r} must be .obj, .stl or .urdf", path=catalogue
        )
    if not path.is_file():
        raise ObjectLibraryError(
            f"{where}: mesh file {relative!r} not found at {path}", path=catalogue
        )
    return path


def _read_part(
    part: Any,
    index: int,
    where: str,
    catalogue: Path,
    T_object_mesh: np.ndarray,
    default_collision: str,
    default_rgb: RGB,
) -> PartSpec:
    part_where = f"{where}, part #{index + 1}"
    _check_fields(part, PART_FIELDS, REQUIRED_PART_FIELDS, part_where, catalogue)
    part_where = f"{where}, part {part['name']!r}"
    rgb = _colour(part["colour"], part_where, catalogue)[1] if "colour" in part else default_rgb
    density = (
        _positive(part, "relative_density", part_where, catalogue, 1000.0)
        if "relative_density" in part
        else 1.0
    )
    mesh_path = _mesh_path(part["mesh"], part_where, catalogue)
    if mesh_path.suffix.lower() == URDF_SUFFIX:
        raise ObjectLibraryError(f"{part_where}: a part's mesh must be OBJ or STL", path=catalogue)
    collision = _collision_mode(part, part_where, catalogue, default_collision)
    return PartSpec(
        name=part["name"].strip(),
        pieces=_mesh_pieces(mesh_path, T_object_mesh, collision),
        colour=rgb,
        relative_density=density,
        caption=part.get("caption"),
    )


def _check_size(specs: list[PartSpec], where: str, catalogue: Path) -> None:
    vertices = np.concatenate([p.vertices for spec in specs for p in spec.pieces])
    extents = vertices.max(axis=0) - vertices.min(axis=0)
    if extents.max() > MESH_MAX_EXTENT_M or extents.max() < MESH_MIN_EXTENT_M:
        raise ObjectLibraryError(
            f"{where}: the object is {np.round(extents, 4).tolist()} m after scaling; expected "
            f"{MESH_MIN_EXTENT_M}..{MESH_MAX_EXTENT_M} m. Meshes must be in metres: set "
            "`scale` (0.001 for millimetres)",
            path=catalogue,
        )


# ---- meshes --------------------------------------------------------------------------------
def _load_mesh(path: Path) -> trimesh.Trimesh:
    try:
        loaded = trimesh.load(str(path), force="mesh", process=True)
    except Exception as error:  # trimesh raises many kinds for a broken file
        raise ObjectLibraryError(f"cannot read mesh: {error}", path=path) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ObjectLibraryError(
            "the mesh has no triangles (empty, or not a readable OBJ/STL file)", path=path
        )
    if not np.all(np.isfinite(loaded.vertices)):
        raise ObjectLibraryError("the mesh has non-finite vertex coordinates", path=path)
    return loaded


def _mesh_pieces(path: Path, T_object_mesh: np.ndarray, collision: str) -> list[trimesh.Trimesh]:
    """Convex pieces (object frame, metres) of a mesh file, by the `collision` mode."""
    mesh = _load_mesh(path)
    mesh.apply_transform(T_object_mesh)
    return _convex_pieces(mesh, collision, path)


def _hull_of(mesh: trimesh.Trimesh, path: Path) -> trimesh.Trimesh:
    try:
        piece = shapes.hull(mesh.vertices)
    except ValueError:
        raise ObjectLibraryError(
            "the mesh is flat (no volume); a closed 3D shape is needed", path=path
        ) from None
    if piece.volume < MESH_MIN_VOLUME_M3:
        raise ObjectLibraryError(
            f"the mesh encloses only {piece.volume:.2e} m^3 after scaling; check `scale`",
            path=path,
        )
    return piece


def _is_convex(mesh: trimesh.Trimesh, hull: trimesh.Trimesh) -> bool:
    return bool(mesh.is_watertight and mesh.volume >= (1.0 - CONVEX_VOLUME_TOLERANCE) * hull.volume)


def _convex_pieces(mesh: trimesh.Trimesh, collision: str, path: Path) -> list[trimesh.Trimesh]:
    hull = _hull_of(mesh, path)
    if collision == "convex":
        return [hull]
    if collision in ("auto", "pieces"):
        if collision == "auto" and _is_convex(mesh, hull):
            return [hull]
        components = [c for c in mesh.split(only_watertight=False) if len(c.faces) >= 4]
        hulls = []
        for component in components:
            try:
                hulls.append(shapes.hull(component.vertices))
            except ValueError:
                continue  # a stray flat sliver adds nothing to the collision shape
        if collision == "pieces":
            if not hulls:
                raise ObjectLibraryError("no closed pieces in the mesh", path=path)
            return hulls
        if len(hulls) > 1 and all(
            _is_convex(c, h) for c, h in zip(components, hulls, strict=False)
        ):
            return hulls
    return _vhacd_pieces(mesh, path)


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    """V-HACD prints its progress straight to file descriptor 1; keep the logs readable."""
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _vhacd_pieces(mesh: trimesh.Trimesh, path: Path) -> list[trimesh.Trimesh]:
    """Convex decomposition with PyBullet's V-HACD, cached by the mesh's content."""
    digest = hashlib.sha1(
        np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes()
        + np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes()
        + repr(sorted(VHACD_PARAMETERS.items())).encode()
    ).hexdigest()[:20]
    folder = cache_dir() / "vhacd"
    out = folder / f"{digest}.obj"
    if not out.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        source = folder / f"{digest}.in.obj"
        mesh.export(str(source))
        log.info("decomposing %s into convex pieces (V-HACD), cached as %s", path, out)
        with _stdout_silenced():
            pybullet.vhacd(
                str(source), str(out) + ".part", str(folder / f"{digest}.log"), **VHACD_PARAMETERS
            )
        partial = Path(str(out) + ".part")
        if not partial.is_file():
            raise ObjectLibraryError("V-HACD could not decompose the mesh", path=path)
        partial.replace(out)  # atomic: a parallel loader never reads half a file
        source.unlink(missing_ok=True)
    decomposed = cast(trimesh.Trimesh, trimesh.load(str(out), force="mesh", process=False))
    pieces = []
    for component in decomposed.split(only_watertight=False):
        try:
            pieces.append(shapes.hull(component.vertices))
        except ValueError:
            continue
    if not pieces:
        raise ObjectLibraryError("V-HACD returned no convex pieces", path=path)
    return pieces


# ---- URDF ----------------------------------------------------------------------------------
def _urdf_floats(
    element: ET.Element, attribute: str, default: str, count: int, urdf: Path
) -> list[float]:
    """`count` numbers of `element`'s `attribute` (`default` when absent), else the error."""
    text = element.get(attribute, default)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        values = []
    if len(values) != count or not all(np.isfinite(values)):
        raise ObjectLibraryError(
            f"<{element.tag} {attribute}={text!r}> must be {count} finite number"
            + ("s" if count > 1 else ""),
            path=urdf,
        )
    return values


def _origin(element: ET.Element | None, urdf: Path) -> np.ndarray:
    T = np.eye(4)
    if element is None:
        return T
    xyz = _urdf_floats(element, "xyz", "0 0 0", 3, urdf)
    rpy = _urdf_floats(element, "rpy", "0 0 0", 3, urdf)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # URDF: fixed-axis roll, pitch, yaw
    T[:3, 3] = xyz
    return T


def _urdf_rgb(colour: ET.Element, urdf: Path) -> RGB:
    r, g, b, _ = _urdf_floats(colour, "rgba", "0.5 0.5 0.5 1", 4, urdf)
    return (round(255 * r), round(255 * g), round(255 * b))


def _urdf_visual_rgb(visual: ET.Element, materials: dict[str, RGB], urdf: Path) -> RGB | None:
    material = visual.find("material")
    if material is None:
        return None
    colour = material.find("color")
    if colour is not None and colour.get("rgba"):
        return _urdf_rgb(colour, urdf)
    return materials.get(material.get("name", ""))


def _urdf_geometry(
    geometry: ET.Element, T_link_geometry: np.ndarray, urdf: Path, collision: str
) -> list[trimesh.Trimesh]:
    """Convex pieces of one <geometry>, in its link's frame."""
    box, cylinder, sphere, mesh = (
        geometry.find(tag) for tag in ("box", "cylinder", "sphere", "mesh")
    )
    if box is not None:
        size_x, size_y, size_z = _urdf_floats(box, "size", "", 3, urdf)
        return [shapes.transformed(shapes.box((size_x, size_y, size_z)), T_link_geometry)]
    if cylinder is not None:
        (radius,) = _urdf_floats(cylinder, "radius", "0", 1, urdf)
        (length,) = _urdf_floats(cylinder, "length", "0", 1, urdf)
        return [shapes.transformed(shapes.cylinder(radius, length), T_link_geometry)]
    if sphere is not None:
        (radius,) = _urdf_floats(sphere, "radius", "0", 1, urdf)
        ball = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        return [shapes.transformed(shapes.hull(ball.vertices), T_link_geometry)]
    if mesh is not None:
        filename = mesh.get("filename", "")
        if filename.startswith("package://"):
            filename = filename.split("/", 3)[-1]  # package://<pkg>/<path>: relative to the URDF
        path = (urdf.parent / filename).resolve()
        if not path.is_file() or path.suffix.lower() not in MESH_SUFFIXES:
            raise ObjectLibraryError(
                f"mesh {mesh.get('filename')!r} (OBJ or STL) not found", path=urdf
            )
        scale = np.eye(4)
        scale[:3, :3] = np.diag(_urdf_floats(mesh, "scale", "1 1 1", 3, urdf))
        return _mesh_pieces(path, T_link_geometry @ scale, collision)
    raise ObjectLibraryError("a <geometry> must hold a box, cylinder, sphere or mesh", path=urdf)


def _urdf_parts(
    urdf: Path, T_object_urdf: np.ndarray, collision: str, override_rgb: RGB | None
) -> list[PartSpec]:
    """One part per URDF link with geometry, placed through the (fixed) joint tree."""
    try:
        robot = ET.parse(urdf).getroot()
    except ET.ParseError as error:
        raise ObjectLibraryError(f"not valid XML: {error}", path=urdf) from None
    if robot.tag != "robot":
        raise ObjectLibraryError(f"the root element is <{robot.tag}>, expected <robot>", path=urdf)
    links = {link.get("name", ""): link for link in robot.findall("link")}
    if not links:
        raise ObjectLibraryError("the URDF has no <link>", path=urdf)
    materials: dict[str, RGB] = {}
    for material in robot.findall("material"):
        colour = material.find("color")
        if colour is not None:
            materials[material.get("name", "")] = _urdf_rgb(colour, urdf)
    parent_of: dict[str, tuple[str, np.ndarray]] = {}
    for joint in robot.findall("joint"):
        if joint.get("type") != "fixed":
            raise ObjectLibraryError(
                f"joint {joint.get('name')!r} is {joint.get('type')!r}; objects must be rigid "
                "(fixed joints only)",
                path=urdf,
            )
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None:
            raise ObjectLibraryError(
                f"joint {joint.get('name')!r} lacks parent or child", path=urdf
            )
        parent_of[child.get("link", "")] = (
            parent.get("link", ""),
            _origin(joint.find("origin"), urdf),
        )

    def T_root_link(name: str, depth: int = 0) -> np.ndarray:
        if depth > len(links):
            raise ObjectLibraryError("the joints form a loop", path=urdf)
        if name not in parent_of:
            return np.eye(4)
        parent, T_parent_child = parent_of[name]
        return T_root_link(parent, depth + 1) @ T_parent_child

    specs = []
    for name, link in links.items():
        elements = link.findall("collision") or link.findall("visual")
        if not elements:
            continue
        pieces = []
        for element in elements:
            geometry = element.find("geometry")
            if geometry is None:
                raise ObjectLibraryError(
                    f"link {name!r} has a <{element.tag}> without <geometry>", path=urdf
                )
            T = T_object_urdf @ T_root_link(name) @ _origin(element.find("origin"), urdf)
            pieces.extend(_urdf_geometry(geometry, T, urdf, collision))
        visual = link.find("visual")
        rgb = override_rgb or (
            _urdf_visual_rgb(visual, materials, urdf) if visual is not None else None
        )
        specs.append(PartSpec(name or "body", pieces, colour=rgb or PALETTE["grey"]))
    if not specs:
        raise ObjectLibraryError("no link has any geometry", path=urdf)
    return specs
