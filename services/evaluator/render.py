"""A picture of the hand grasping an object: the evaluator's `render` verb and its offline
command line, `python -m lensdff.evaluator.render` (`lensdff render-grasp`, a PNG).

The world is the evaluator's own (`trials.WorldCache`): the scene rebuilt, the hand placed
at the grasp with its pre-shape, and, with `settle`, the trial's closing phase run (gravity
off, target pinned, fingers driven to `joints_target_rad`), so the picture shows the hand
as the evaluator has it at gravity onset. The camera (`shared/sim/camera.py` `look_at`)
looks at the point between the palm and the object, from beside the approach direction
and above, so that both the fingers and the object are in view.

Grasp files are JSON objects with the `Grasp` message's fields, arrays as nested lists
(`grasp_to_json` writes one); they are validated by `lensdff.shared.messages.Grasp`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet
from lensdff.evaluator.config import TrialProtocol
from lensdff.evaluator.trials import WorldCache, close_fingers, place_hand
from lensdff.shared.errors import BadRequestError, LensdffError
from lensdff.shared.messages import MAX_RENDER_SIDE, MIN_RENDER_SIDE, Grasp, Scene
from lensdff.shared.sim.camera import CameraIntrinsics, look_at, render_observation
from lensdff.shared.sim.objects import ObjectLibrary
from lensdff.shared.sim.scene import make_scene, scene_object
from PIL import Image

log = logging.getLogger(__name__)

GRASP_ARRAY_FIELDS = ("T_world_palm", "joints_pre_rad", "joints_target_rad")


@dataclass(frozen=True)
class GraspView:
    """Where the picture's camera stands, relative to the palm and the object."""

    distance_m: float = 0.42  # from the point looked at
    elevation_rad: float = math.radians(30.0)  # above the horizontal
    # Turned this far about world z from "behind the hand, looking along the approach".
    azimuth_rad: float = math.radians(55.0)
    palm_weight: float = 0.4  # point looked at: this far from the object toward the palm


@dataclass(frozen=True)
class ExampleWrap:
    """The demonstration grasp: a cylindrical side wrap (the can wrap of the tests).

    Palm frame: x toward the object's vertical axis, y down, z along the fingers; the axis
    point `grip_height_m` above the object's origin sits `palm_gap_m` in front of the palm
    and `finger_offset_m` toward the fingers.
    """

    grip_height_m: float = 0.06
    palm_gap_m: float = 0.036
    finger_offset_m: float = 0.055
    thumb_target_rad: tuple[float, float, float] = (0.25, 1.4, 1.1)  # abduct, then curl
    finger_target_rad: tuple[float, float] = (1.3, 1.0)  # j1, j2 of the four fingers


VIEW = GraspView()
EXAMPLE_WRAP = ExampleWrap()


def example_wrap(
    scene: Scene, target: str, approach_yaw_rad: float = 0.0, wrap: ExampleWrap = EXAMPLE_WRAP
) -> Grasp:
    """A cylindrical wrap of `target` from the side, approaching along world yaw
    `approach_yaw_rad` (0: from the robot's -x side, along +x)."""
    item = scene_object(scene, target)
    centre = item.T_world_object[:3, 3] + np.array([0.0, 0.0, wrap.grip_height_m])
    x = np.array([math.cos(approach_yaw_rad), math.sin(approach_yaw_rad), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    z = np.cross(x, y)
    T_world_palm = np.eye(4)
    T_world_palm[:3, :3] = np.stack([x, y, z], axis=1)
    T_world_palm[:3, 3] = centre - wrap.palm_gap_m * x - wrap.finger_offset_m * z
    target_rad = np.zeros(15)
    target_rad[0:3] = wrap.thumb_target_rad
    for finger in range(1, 5):
        target_rad[3 * finger + 1 : 3 * finger + 3] = wrap.finger_target_rad
    return Grasp(
        primitive="cylindrical",
        T_world_palm=T_world_palm,
        joints_pre_rad=np.zeros(15),
        joints_target_rad=target_rad,
    )


def grasp_view_pose(
    T_world_palm: np.ndarray, T_world_object: np.ndarray, view: GraspView = VIEW
) -> np.ndarray:
    """`T_world_camera: (4, 4)` (OpenCV) looking at the palm (4, 4) and object (4, 4)."""
    palm, centre = T_world_palm[:3, 3], T_world_object[:3, 3]
    looked_at = centre + view.palm_weight * (palm - centre)
    approach = centre - palm
    yaw = math.atan2(approach[1], approach[0]) if np.linalg.norm(approach[:2]) > 1e-6 else 0.0
    yaw += math.pi + view.azimuth_rad  # start behind the hand, then turn aside
    direction = np.array(
        [
            math.cos(view.elevation_rad) * math.cos(yaw),
            math.cos(view.elevation_rad) * math.sin(yaw),
            math.sin(view.elevation_rad),
        ]
    )
    return look_at(looked_at + view.distance_m * direction, looked_at)


@dataclass(frozen=True)
class GraspPicture:
    """A rendered grasp: the picture and, after closing, the hand's contacts."""

    rgb: np.ndarray  # (height, width, 3) uint8
    # Hand links touching the target when closing ended; None when the fingers did not close.
    contacts: int | None


def render_grasp_view(
    scene: Scene,
    target: str,
    grasp: Grasp,
    width: int = 640,
    height: int = 480,
    settle: bool = True,
    *,
    with_hand: bool = True,
    protocol: TrialProtocol | None = None,
    library: ObjectLibrary | None = None,
) -> GraspPicture:
    """The hand at `grasp` on `target` in `scene`, seen by the grasp camera (`GraspView`).

    `target` is an object's name in `scene`, or its category or alias if only one object
    has it (`SceneError` otherwise). `settle` runs the trial's closing phase first;
    `with_hand=False` renders the same view with the hand taken out of sight (a reference
    picture for tests). The evaluator's `render` verb calls this in a worker process.
    """
    item = scene_object(scene, target, library)
    protocol = protocol or TrialProtocol()
    worlds = WorldCache(max_worlds=1, library=library)
    contacts = None
    try:
        built = worlds.get(scene)
        place_hand(built, grasp, protocol)
        if settle:
            contacts = close_fingers(built.world, built.hand, item.name, grasp, protocol)
        if not with_hand:
            pybullet.resetBasePositionAndOrientation(
                built.hand.body_id,
                [0.0, 0.0, built.world.table_top_z_m - protocol.away_depth_m],
                [0.0, 0.0, 0.0, 1.0],
                physicsClientId=built.client_id,
            )
        T_world_camera = grasp_view_pose(grasp.T_world_palm, item.T_world_object)
        observation = render_observation(
            built.client_id, T_world_camera, CameraIntrinsics.d435(width, height)
        )
    finally:
        worlds.close()
    return GraspPicture(rgb=observation.rgb, contacts=contacts)


def render_grasp(
    scene: Scene,
    target: str,
    grasp: Grasp,
    width: int = 640,
    height: int = 480,
    settle: bool = True,
    *,
    with_hand: bool = True,
    protocol: TrialProtocol | None = None,
    library: ObjectLibrary | None = None,
) -> np.ndarray:
    """`rgb: (height, width, 3) uint8` of the hand at `grasp` on `target` in `scene`
    (`render_grasp_view`'s picture, same options)."""
    picture = render_grasp_view(
        scene,
        target,
        grasp,
        width,
        height,
        settle,
        with_hand=with_hand,
        protocol=protocol,
        library=library,
    )
    return picture.rgb


def render_grasp_png(
    scene: Scene,
    target: str,
    grasp: Grasp,
    path: str | Path,
    width: int = 640,
    height: int = 480,
    settle: bool = True,
    **options: object,
) -> Path:
    """Render as `render_grasp` (same options) and save the picture to `path` (PNG)."""
    rgb = render_grasp(scene, target, grasp, width, height, settle, **options)  # type: ignore[arg-type]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb, mode="RGB").save(path, format="PNG")
    log.info("wrote %s (%dx%d)", path, width, height)
    return path


# ---- grasp files ----------------------------------------------------------------------------
def grasp_to_json(grasp: Grasp) -> str:
    """A grasp file's text: the `Grasp` fields, arrays as nested lists."""
    fields = grasp.model_dump(mode="python")
    for name in GRASP_ARRAY_FIELDS:
        fields[name] = np.asarray(fields[name]).tolist()
    return json.dumps(fields, indent=2)


def grasp_from_json(text: str, source: str = "grasp file") -> Grasp:
    """Parse a grasp file; `BadRequestError` naming `source` if it is not a valid grasp."""
    try:
        fields = json.loads(text)
    except json.JSONDecodeError as error:
        raise BadRequestError(f"{source} is not JSON: {error}") from None
    if not isinstance(fields, dict):
        raise BadRequestError(f"{source} must hold a JSON object with the Grasp fields")
    missing = [name for name in GRASP_ARRAY_FIELDS if name not in fields]
    if missing:
        raise BadRequestError(f"{source} lacks {', '.join(missing)}")
    try:
        for name in GRASP_ARRAY_FIELDS:
            fields[name] = np.asarray(fields[name], dtype=np.float64)
        return Grasp.model_validate(fields)
    except (ValueError, TypeError) as error:  # pydantic's ValidationError is a ValueError
        raise BadRequestError(f"{source} is not a valid grasp: {error}") from None


# ---- command line ----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lensdff render-grasp",
        description="Write a PNG of the hand grasping an object in a simulated scene.",
    )
    parser.add_argument("--scene-seed", type=int, default=3, help="scene seed (default 3)")
    parser.add_argument(
        "--object", default="soup can", help="the object to grasp, alone on the table"
    )
    parser.add_argument(
        "--grasp-file",
        type=Path,
        help="JSON grasp (Grasp fields, arrays as lists); default: the example side wrap",
    )
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument(
        "--no-close", action="store_true", help="show the pre-shape, do not close the fingers"
    )
    return parser


def render_grasp_main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if not (
            MIN_RENDER_SIDE <= args.width <= MAX_RENDER_SIDE
            and MIN_RENDER_SIDE <= args.height <= MAX_RENDER_SIDE
        ):
            raise BadRequestError(
                f"--width and --height must be {MIN_RENDER_SIDE}..{MAX_RENDER_SIDE} pixels"
            )
        scene = make_scene(args.scene_seed, [args.object], n_objects=1)
        target = scene.objects[0].name
        if args.grasp_file is None:
            grasp = example_wrap(scene, target)
        else:
            try:
                text = args.grasp_file.read_text()
            except OSError as error:
                raise BadRequestError(f"cannot read {args.grasp_file}: {error}") from None
            grasp = grasp_from_json(text, str(args.grasp_file))
        path = render_grasp_png(
            scene, target, grasp, args.out, args.width, args.height, settle=not args.no_close
        )
    except LensdffError as error:
        print(f"render-grasp: {error}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(render_grasp_main())
