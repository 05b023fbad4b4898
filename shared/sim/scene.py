"""Scenes: a table with objects dropped onto it and settled, deterministic for a seed.

`make_scene` lays objects out without overlap, drops them from a few millimetres, lets
PyBullet (DIRECT mode) settle them into stable resting poses and returns the
`lensdff.shared.messages.Scene` message. `build_world` rebuilds that world (table plus the
objects at their recorded poses) in any client: the renderer and the evaluator both use it.

World frame: the table frame (z up, metres), table top at z = `TABLE.top_z_m` = 0, table
centred on the origin, robot on the -x side. See `config.py` for every constant.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import pybullet
from lensdff.shared.errors import BadRequestError
from lensdff.shared.messages import Scene, SceneObject
from lensdff.shared.sim.bullet import (
    LoadedObject,
    load_object,
    load_table,
    object_name_of_body,
    object_pose,
)
from lensdff.shared.sim.config import PHYSICS, PLACEMENT, TABLE
from lensdff.shared.sim.objects.library import ObjectLibrary, default_library
from lensdff.shared.sim.objects.model import ObjectModel

log = logging.getLogger(__name__)

SCENE_ID_MAX = 128  # the message's limit


class SceneError(BadRequestError, ValueError):
    """A scene that cannot be made or used: too many objects, no room, an unknown target."""


@dataclass
class SimWorld:
    """A built world in one PyBullet client: the table and the objects by scene name."""

    client_id: int
    table_body_id: int
    table_top_z_m: float
    objects: dict[str, LoadedObject] = field(default_factory=dict)

    def object_name(self, body_id: int) -> str | None:
        """The scene name of a body ("table" for the table), None for bodies not ours."""
        return object_name_of_body(body_id, self.client_id)

    def poses(self) -> dict[str, np.ndarray]:
        """Current `T_world_object: (4, 4)` of every object, by name."""
        return {name: object_pose(loaded) for name, loaded in self.objects.items()}


@contextmanager
def direct_client() -> Iterator[int]:
    """A private headless PyBullet client (DIRECT mode), disconnected on exit."""
    client_id = pybullet.connect(pybullet.DIRECT)
    if client_id < 0:
        raise RuntimeError("PyBullet could not start a DIRECT client")
    try:
        yield client_id
    finally:
        pybullet.disconnect(physicsClientId=client_id)


def configure_physics(client_id: int) -> None:
    """Gravity, time step and solver iterations of `PHYSICS` on one client."""
    pybullet.setGravity(0.0, 0.0, -PHYSICS.gravity_m_s2, physicsClientId=client_id)
    pybullet.setTimeStep(PHYSICS.time_step_s, physicsClientId=client_id)
    pybullet.setPhysicsEngineParameter(
        numSolverIterations=PHYSICS.solver_iterations,
        deterministicOverlappingPairs=1,
        physicsClientId=client_id,
    )


def build_world(
    scene: Scene,
    client_id: int,
    *,
    library: ObjectLibrary | None = None,
    reset: bool = True,
    visual: bool = True,
) -> SimWorld:
    """Rebuild `scene` in client `client_id`: the table and each object at its pose.

    `visual=False` builds the objects without render meshes (see `load_object`): for
    worlds that are simulated, never rendered.

    With `reset` (default) the client is emptied first, so a long-lived renderer does not
    accumulate bodies. Gravity and the time step are set from `PHYSICS`; the evaluator
    may change them afterwards. Objects take the mass and friction the scene records.
    """
    library = library or default_library()
    if reset:
        pybullet.resetSimulation(physicsClientId=client_id)
    configure_physics(client_id)
    world = SimWorld(
        client_id=client_id,
        table_body_id=load_table(client_id, scene.table_height_m),
        table_top_z_m=scene.table_height_m,
    )
    for item in scene.objects:
        model = library.build(item.category, item.seed)
        world.objects[item.name] = load_object(
            model,
            client_id,
            item.T_world_object,
            name=item.name,
            mass_kg=item.mass_kg,
            friction=item.friction,
            visual=visual,
        )
    return world


def settle(world: SimWorld, max_s: float = PLACEMENT.settle_max_s) -> float:
    """Step until every object is still (see `PLACEMENT`) or `max_s` passes; the time taken."""
    steps_per_check = max(1, round(PLACEMENT.settle_check_every_s / PHYSICS.time_step_s))
    quiet_needed = max(1, round(PLACEMENT.settle_quiet_s / PLACEMENT.settle_check_every_s))
    quiet, elapsed_s = 0, 0.0
    while elapsed_s < max_s:
        for _ in range(steps_per_check):
            pybullet.stepSimulation(physicsClientId=world.client_id)
        elapsed_s += steps_per_check * PHYSICS.time_step_s
        still = True
        for loaded in world.objects.values():
            linear, angular = pybullet.getBaseVelocity(
                loaded.body_id, physicsClientId=world.client_id
            )
            if (
                np.linalg.norm(linear) > PLACEMENT.settle_linear_speed_m_s
                or np.linalg.norm(angular) > PLACEMENT.settle_angular_speed_rad_s
            ):
                still = False
                break
        quiet = quiet + 1 if still else 0
        if quiet >= quiet_needed:
            break
    return elapsed_s


# ---- layout ----------------------------------------------------------------------------
def _rotation_z(yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def _separated(a_xy: np.ndarray, b_xy: np.ndarray, gap_m: float) -> bool:
    """Whether two convex polygons `(K, 2)` are at least `gap_m` apart along some edge normal."""
    for polygon in (a_xy, b_xy):
        edges = np.roll(polygon, -1, axis=0) - polygon
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        proj_a, proj_b = a_xy @ normals.T, b_xy @ normals.T
        if np.any(
            (proj_a.min(axis=0) - proj_b.max(axis=0) >= gap_m)
            | (proj_b.min(axis=0) - proj_a.max(axis=0) >= gap_m)
        ):
            return True
    return False


def _layout(models: Sequence[ObjectModel], rng: np.random.Generator) -> list[np.ndarray] | None:
    """Non-overlapping upright poses `T_world_object: (4, 4)` in the placement region."""
    half = np.array([PLACEMENT.region_half_x_m, PLACEMENT.region_half_y_m])
    placed: list[np.ndarray] = []
    poses: list[np.ndarray] = []
    for model in models:
        footprint = model.footprint_xy()
        for _ in range(PLACEMENT.max_tries_per_object):
            yaw = float(rng.uniform(0.0, 2.0 * np.pi))
            turned = footprint @ _rotation_z(yaw).T
            low = -half - turned.min(axis=0)
            high = half - turned.max(axis=0)
            if np.any(high < low):
                continue
            xy = rng.uniform(low, high)
            polygon = turned + xy
            if all(_separated(polygon, other, PLACEMENT.gap_m) for other in placed):
                placed.append(polygon)
                T = np.eye(4)
                T[:2, :2] = _rotation_z(yaw)
                T[:2, 3] = xy
                T[2, 3] = TABLE.top_z_m + PLACEMENT.drop_height_m
                poses.append(T)
                break
        else:
            return None
    return poses


def _on_table(T_world_object: np.ndarray) -> bool:
    margin = PLACEMENT.off_table_margin_m
    x, y, z = T_world_object[:3, 3]
    return (
        abs(x) <= PLACEMENT.region_half_x_m + margin
        and abs(y) <= PLACEMENT.region_half_y_m + margin
        and z > TABLE.top_z_m - 0.05
    )


def _scene_id(seed: int, names: Sequence[str]) -> str:
    readable = f"scene-{seed}-" + "+".join(name.replace(" ", "_") for name in names)
    if len(readable) <= SCENE_ID_MAX:
        return readable
    digest = hashlib.sha1("|".join(names).encode()).hexdigest()[:10]
    return f"scene-{seed}-{digest}"


def _scene_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(int(seed) % (1 << 64))


def make_scene(
    seed: int,
    object_names: Sequence[str] | None = None,
    n_objects: int = 3,
    *,
    library: ObjectLibrary | None = None,
) -> Scene:
    """A settled table scene, identical for the same arguments and library.

    `object_names` are categories or aliases ("cup", "soup"), placed in that order, of any
    split; when None, `n_objects` distinct "train" categories are drawn by the seed. A name
    used twice gets a number ("mug", "mug 2"). Each object's size and colour come from an
    instance seed drawn from `seed`.
    """
    library = library or default_library()
    rng = _scene_rng(seed)
    if object_names is None:
        # Only the "train" split, in library order (docs/perception.md): random scenes never
        # show an object the vision model was not trained on.
        train_names = library.names(split="train")
        if not 1 <= n_objects <= min(PLACEMENT.max_objects, len(train_names)):
            raise SceneError(
                f"n_objects must be 1..{min(PLACEMENT.max_objects, len(train_names))}, "
                f"got {n_objects}"
            )
        picks = rng.permutation(len(train_names))[:n_objects]  # choice() correlates across seeds
        categories = [train_names[int(i)] for i in picks]
    else:
        if not 1 <= len(object_names) <= PLACEMENT.max_objects:
            raise SceneError(
                f"a scene holds 1..{PLACEMENT.max_objects} objects, got {len(object_names)}"
            )
        categories = [library.resolve(name) for name in object_names]
    instance_seeds = [int(s) for s in rng.integers(0, 2**31, size=len(categories))]
    models = [library.build(c, s) for c, s in zip(categories, instance_seeds, strict=True)]
    names = _unique_names(categories)

    for attempt in range(PLACEMENT.max_layouts):
        poses = _layout(models, rng)
        if poses is None:
            continue
        settled = _settled_poses(models, names, poses)
        if settled is not None:
            log.debug("scene %d settled on layout %d", seed, attempt)
            objects = [
                SceneObject(
                    name=name,
                    category=model.category,
                    seed=instance_seed,
                    T_world_object=T,
                    mass_kg=model.mass_kg,
                    friction=model.friction,
                )
                for name, model, instance_seed, T in zip(
                    names, models, instance_seeds, settled, strict=True
                )
            ]
            return Scene(
                scene_id=_scene_id(seed, names),
                seed=seed,
                table_height_m=TABLE.top_z_m,
                objects=objects,
            )
    raise SceneError(
        f"could not place {', '.join(categories)} on the table in {PLACEMENT.max_layouts} "
        "layouts; use fewer or smaller objects"
    )


def _unique_names(categories: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    names = []
    for category in categories:
        seen[category] = seen.get(category, 0) + 1
        names.append(category if seen[category] == 1 else f"{category} {seen[category]}")
    return names


def _settled_poses(
    models: Sequence[ObjectModel], names: Sequence[str], poses: Sequence[np.ndarray]
) -> list[np.ndarray] | None:
    """Drop the objects in a private client; their resting poses, or None if one fell off."""
    with direct_client() as client_id:
        configure_physics(client_id)
        world = SimWorld(client_id, load_table(client_id), TABLE.top_z_m)
        for model, name, T in zip(models, names, poses, strict=True):
            world.objects[name] = load_object(model, client_id, T, name=name)
        settle(world)
        settled = [object_pose(world.objects[name]) for name in names]
    if not all(_on_table(T) for T in settled):
        return None
    return [_orthonormalised(T) for T in settled]


def _orthonormalised(T: np.ndarray) -> np.ndarray:
    """`T` with its rotation block snapped to the nearest rotation (float drift only)."""
    u, _, vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = u @ vt
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def scene_object(scene: Scene, name: str, library: ObjectLibrary | None = None) -> SceneObject:
    """The object called `name` in `scene`, or the only one of that category or alias.

    `SceneError` lists the scene's names when none (or more than one) matches.
    """
    for item in scene.objects:
        if item.name == name:
            return item
    library = library or default_library()
    if name in library:
        category = library.resolve(name)
        matches = [item for item in scene.objects if item.category == category]
        if len(matches) == 1:
            return matches[0]
        if matches:
            raise SceneError(
                f"{name!r} is ambiguous in scene {scene.scene_id}: "
                f"{', '.join(item.name for item in matches)}"
            )
    raise SceneError(
        f"scene {scene.scene_id} has no object {name!r}; it has: "
        f"{', '.join(item.name for item in scene.objects)}"
    )
