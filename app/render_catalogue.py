"""Render the object library as a contact sheet, and print its table for docs/objects.md.

    python -m lensdff.app.render_catalogue docs/img/objects
    python -m lensdff.app.render_catalogue docs/img/objects --catalogue my_objects/
    python -m lensdff.app.render_catalogue --table      # the markdown tables

Each tile is one instance (seed 0 unless --seed) standing alone on the table, seen from
the robot's side, exactly as the camera module renders it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from lensdff.shared.messages import Scene, SceneObject
from lensdff.shared.sim.camera import CameraIntrinsics, orbit_view, render_observation
from lensdff.shared.sim.config import TABLE
from lensdff.shared.sim.objects.library import ObjectLibrary
from lensdff.shared.sim.scene import build_world, direct_client
from PIL import Image, ImageDraw, ImageFont

log = logging.getLogger(__name__)

TILE_PX = 200
LABEL_PX = 22
COLUMNS = 6
VIEW_AZIMUTH_DEG = -40.0  # from the +x side, where handles and faces point
VIEW_ELEVATION_DEG = 35.0
SEEDS_FOR_RANGES = 16  # instances measured for the size and mass ranges in the table


def _single_object_scene(library: ObjectLibrary, name: str, seed: int) -> Scene:
    model = library.build(name, seed)
    return Scene(
        scene_id=f"catalogue-{name.replace(' ', '_')}",
        seed=seed,
        table_height_m=TABLE.top_z_m,
        objects=[
            SceneObject(
                name=model.category,
                category=model.category,
                seed=seed,
                T_world_object=np.eye(4),
                mass_kg=model.mass_kg,
                friction=model.friction,
            )
        ],
    )


def render_tile(library: ObjectLibrary, name: str, seed: int, client_id: int) -> np.ndarray:
    """One object alone on the table, framed to fill the tile: `(TILE_PX, TILE_PX, 3)` uint8."""
    model = library.build(name, seed)
    # A square tile with a moderate field of view (35 deg), so small and long objects both fit.
    focal_px = 1.6 * TILE_PX
    camera = CameraIntrinsics(
        width=TILE_PX,
        height=TILE_PX,
        fx=focal_px,
        fy=focal_px,
        cx=TILE_PX / 2 - 0.5,
        cy=TILE_PX / 2 - 0.5,
    )
    build_world(_single_object_scene(library, name, seed), client_id, library=library)
    center = model.bounds_m.mean(axis=0)
    distance = model.bounding_radius_m / np.tan(0.85 * camera.min_half_fov_rad)
    T_world_camera = orbit_view(center, distance, VIEW_AZIMUTH_DEG, VIEW_ELEVATION_DEG)
    return render_observation(client_id, T_world_camera, camera).rgb


def contact_sheet(library: ObjectLibrary, names: Sequence[str], seed: int = 0) -> Image.Image:
    """All `names` as labelled tiles on one image."""
    rows = (len(names) + COLUMNS - 1) // COLUMNS
    sheet = Image.new("RGB", (COLUMNS * TILE_PX, rows * (TILE_PX + LABEL_PX)), "white")
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    with direct_client() as client_id:
        for index, name in enumerate(names):
            row, column = divmod(index, COLUMNS)
            x, y = column * TILE_PX, row * (TILE_PX + LABEL_PX)
            sheet.paste(Image.fromarray(render_tile(library, name, seed, client_id)), (x, y))
            label = library.build(name, seed).caption
            width = draw.textlength(label, font=font)
            draw.text((x + (TILE_PX - width) / 2, y + TILE_PX + 5), label, fill="black", font=font)
    return sheet


def category_table(library: ObjectLibrary) -> str:
    """The markdown table of docs/objects.md: one row per category, ranges over 16 seeds."""
    lines = [
        "| name | aliases | parts | size L x W x H (mm) | mass (kg) | friction "
        "| caption (seed 0) |",
        "|---|---|---|---|---|---|---|",
    ]
    for category in library:
        models = [library.build(category.name, seed) for seed in range(SEEDS_FOR_RANGES)]
        extents = np.array([m.extents_m for m in models]) * 1000.0
        low, high = extents.min(axis=0), extents.max(axis=0)
        size = " x ".join(
            f"{lo:.0f}" if round(lo) == round(hi) else f"{lo:.0f}-{hi:.0f}"
            for lo, hi in zip(low, high, strict=True)
        )
        masses = [m.mass_kg for m in models]
        mass = (
            f"{min(masses):.3f}"
            if round(min(masses), 3) == round(max(masses), 3)
            else f"{min(masses):.3f}-{max(masses):.3f}"
        )
        parts = ", ".join(models[0].part_names)
        aliases = ", ".join(category.aliases)
        lines.append(
            f"| {category.name} | {aliases} | {parts} | {size} | {mass} | "
            f"{category.friction:g} | {models[0].caption} |"
        )
    return "\n".join(lines)


def description_table(library: ObjectLibrary) -> str:
    """The second docs table: what each category is, and the colours a seed draws from."""
    lines = ["| name | what it is | colours |", "|---|---|---|"]
    for category in library:
        lines.append(
            f"| {category.name} | {category.description} | {', '.join(category.colours)} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", type=Path, help="where catalogue.png goes")
    parser.add_argument(
        "--catalogue", action="append", default=[], help="a user catalogue to include"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--table", action="store_true", help="print the markdown tables")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    library = ObjectLibrary.builtin()
    for catalogue in args.catalogue:
        library.load_catalogue(catalogue)
    if args.table:
        print(category_table(library), description_table(library), sep="\n\n")
    if args.out_dir is not None:
        args.out_dir.mkdir(parents=True, exist_ok=True)
        path = args.out_dir / "catalogue.png"
        contact_sheet(library, library.names(), args.seed).save(path, optimize=True)
        log.info("wrote %s (%d objects, %.0f kB)", path, len(library), path.stat().st_size / 1e3)
    if args.out_dir is None and not args.table:
        parser.error("give an output folder, --table, or both")
    return 0


if __name__ == "__main__":
    sys.exit(main())
