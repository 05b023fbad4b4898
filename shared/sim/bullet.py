"""Objects as PyBullet multibodies, in an explicit client.

Every call names its `physicsClientId`: several clients run side by side (one per worker
process or thread), and the implicit default client would mix them up.

Layout of a loaded object: one link per convex piece, all welded to the base with fixed
joints. PyBullet uses the convex hull of each link's mesh, so a hollow mug stays hollow;
each link carries its piece's share of the mass (by volume and the part's density) and the
piece's own inertia. The base link frame is the object frame; PyBullet reports the base's
*inertial* frame, which `object_pose` converts back.

Each body is tagged with PyBullet user data (the object name, its category, and the part
name on every link), so a body id found in a contact or a segmentation mask maps back to the
object in any process that holds the client, without a side table.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import cast

import numpy as np
import pybullet
import trimesh
from lensdff.shared.sim.config import (
    PHYSICS,
    TABLE,
    USER_DATA_CATEGORY,
    USER_DATA_OBJECT_NAME,
    USER_DATA_PART,
)
from lensdff.shared.sim.objects.model import ObjectModel
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

MIN_INERTIA_KG_M2 = 1e-9  # floor for the tiniest pieces (a screwdriver tip), keeps Bullet stable
SMOOTH_SHADE_ANGLE_RAD = np.radians(35.0)  # facets meeting at less than this render smooth
SEAM_TOLERANCE_M = 1e-6  # a face this close to another piece counts as lying on it


@dataclass(frozen=True)
class LoadedObject:
    """An object instance living in one PyBullet client."""

    name: str
    body_id: int
    client_id: int
    model: ObjectModel
    T_object_inertial: np.ndarray  # (4, 4): the base's inertial frame in the object frame
    link_parts: tuple[str, ...]  # part name of every link; index 0 is the base (link -1)
    mass_kg: float
    friction: float

    def part_of_link(self, link_index: int) -> str:
        """The part a link belongs to (`link_index` -1 is the base)."""
        return self.link_parts[link_index + 1]


def pose_matrix(position: tuple[float, ...], quaternion_xyzw: tuple[float, ...]) -> np.ndarray:
    """A (4, 4) transform from PyBullet's position and (x, y, z, w) quaternion."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    T[:3, 3] = position
    return T


def pose_tuple(T: np.ndarray) -> tuple[list[float], list[float]]:
    """PyBullet's (position, (x, y, z, w) quaternion) of a (4, 4) transform."""
    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()


def _principal_frame(piece: trimesh.Trimesh, mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """The piece's principal axes (3, 3 rotation, columns) and inertia diagonal (3,) in kg m^2."""
    components = np.asarray(piece.principal_inertia_components, dtype=np.float64)
    axes = np.array(piece.principal_inertia_vectors, dtype=np.float64).T
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1.0
    scale = mass_kg / (piece.volume * piece.density)
    return axes, np.maximum(components * scale, MIN_INERTIA_KG_M2)


def _inside_or_on(points: np.ndarray, piece: trimesh.Trimesh) -> np.ndarray:
    """Which of `points: (N, 3)` lie inside or on the boundary of a convex piece, `(N,)` bool."""
    normals = piece.face_normals
    offsets = np.einsum("ij,ij->i", normals, piece.triangles[:, 0])
    return np.all(points @ normals.T - offsets <= SEAM_TOLERANCE_M, axis=1)


def _part_visual_mesh(pieces: tuple[trimesh.Trimesh, ...]) -> trimesh.Trimesh:
    """One render mesh for a part: its pieces' outer faces, shaded smoothly across seams.

    A face lying wholly inside or on another piece of the part (the shared side of two mug
    staves, the cap between two bands of an apple) is dropped, so the rest joins into one
    surface whose normals can be averaged across the seams.
    """
    kept = []
    for i, piece in enumerate(pieces):
        triangles = piece.triangles  # (F, 3, 3)
        probes = np.concatenate([triangles, triangles.mean(axis=1, keepdims=True)], axis=1)
        hidden = np.zeros(len(triangles), dtype=bool)
        for j, other in enumerate(pieces):
            if j != i:
                inside = _inside_or_on(probes.reshape(-1, 3), other).reshape(len(triangles), 4)
                hidden |= inside.all(axis=1)
        kept.append(
            trimesh.Trimesh(
                triangles[~hidden].reshape(-1, 3),
                np.arange(3 * int((~hidden).sum())).reshape(-1, 3),
                process=False,
            )
        )
    merged = cast(trimesh.Trimesh, trimesh.util.concatenate(kept))
    merged.merge_vertices()
    return trimesh.graph.smooth_shade(merged, angle=SMOOTH_SHADE_ANGLE_RAD)


def _visual_shape(mesh_link: trimesh.Trimesh, rgba: list[float], client_id: int) -> int:
    return pybullet.createVisualShape(
        pybullet.GEOM_MESH,
        vertices=mesh_link.vertices.tolist(),
        indices=mesh_link.faces.ravel().tolist(),
        normals=mesh_link.vertex_normals.tolist(),
        rgbaColor=rgba,
        physicsClientId=client_id,
    )


def load_object(
    model: ObjectModel,
    client_id: int,
    T_world_object: np.ndarray,
    *,
    name: str | None = None,
    mass_kg: float | None = None,
    friction: float | None = None,
    visual: bool = True,
) -> LoadedObject:
    """Create the multibody of `model` at `T_world_object: (4, 4)` in client `client_id`.

    `name` (default: the category) is the object's name in the scene; `mass_kg` and
    `friction` override the model's (a `SceneObject` carries its own). `visual=False`
    leaves out the render meshes (half the cost of loading): physics only, for bodies no
    camera sees; the dynamics are the same.
    """
    object_name = name or model.category
    total_mass = model.mass_kg if mass_kg is None else float(mass_kg)
    lateral_friction = model.friction if friction is None else float(friction)
    pieces = model.pieces()
    masses = model.piece_masses_kg(total_mass)

    collision_ids: list[int] = []
    visual_ids: list[int] = []
    link_frames: list[np.ndarray] = []  # link origins in the object frame
    inertial: list[tuple[np.ndarray, list[float]]] = []  # inertial frame in the link frame
    inertia_diagonals: list[np.ndarray] = []
    first_link_of_part: dict[int, int] = {}  # part index -> position in `pieces`
    for (part_index, piece), piece_mass in zip(pieces, masses, strict=True):
        center = np.asarray(piece.center_mass, dtype=np.float64)
        is_base = not collision_ids
        # The base link frame is the object frame; every other link sits at its piece's COM.
        origin = np.zeros(3) if is_base else center
        local = piece.copy()
        local.apply_translation(-origin)
        collision_ids.append(
            pybullet.createCollisionShape(
                pybullet.GEOM_MESH, vertices=local.vertices.tolist(), physicsClientId=client_id
            )
        )
        # The first link of each part carries the whole part's visual; the others none.
        if part_index in first_link_of_part or not visual:
            visual_ids.append(-1)
        else:
            first_link_of_part[part_index] = len(visual_ids)
            part = model.parts[part_index]
            part_mesh = _part_visual_mesh(part.pieces)
            part_mesh.apply_translation(-origin)
            rgba = [c / 255.0 for c in part.colour_rgb] + [1.0]
            visual_ids.append(_visual_shape(part_mesh, rgba, client_id))
        axes, diagonal = _principal_frame(piece, float(piece_mass))
        link_frames.append(origin)
        inertial.append((center - origin, Rotation.from_matrix(axes).as_quat().tolist()))
        inertia_diagonals.append(diagonal)

    if min(collision_ids) < 0 or (
        visual and min(visual_ids[i] for i in sorted(set(first_link_of_part.values()))) < 0
    ):
        raise RuntimeError(f"PyBullet refused a shape of {object_name!r} (client {client_id})")

    base_position, base_orientation = pose_tuple(np.asarray(T_world_object, dtype=np.float64))
    n_links = len(pieces) - 1
    body_id = pybullet.createMultiBody(
        baseMass=float(masses[0]),
        baseCollisionShapeIndex=collision_ids[0],
        baseVisualShapeIndex=visual_ids[0],
        basePosition=base_position,
        baseOrientation=base_orientation,
        baseInertialFramePosition=inertial[0][0].tolist(),
        baseInertialFrameOrientation=inertial[0][1],
        linkMasses=[float(m) for m in masses[1:]],
        linkCollisionShapeIndices=collision_ids[1:],
        linkVisualShapeIndices=visual_ids[1:],
        linkPositions=[frame.tolist() for frame in link_frames[1:]],
        linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n_links,
        linkInertialFramePositions=[offset.tolist() for offset, _ in inertial[1:]],
        linkInertialFrameOrientations=[quat for _, quat in inertial[1:]],
        linkParentIndices=[0] * n_links,
        linkJointTypes=[pybullet.JOINT_FIXED] * n_links,
        linkJointAxis=[[0.0, 0.0, 1.0]] * n_links,
        physicsClientId=client_id,
    )
    if body_id < 0:
        raise RuntimeError(f"PyBullet could not create {object_name!r} (client {client_id})")

    link_parts = tuple(model.parts[part_index].name for part_index, _ in pieces)
    for link_index in range(-1, n_links):
        pybullet.changeDynamics(
            body_id,
            link_index,
            lateralFriction=lateral_friction,
            rollingFriction=PHYSICS.rolling_friction,
            spinningFriction=PHYSICS.spinning_friction,
            restitution=PHYSICS.restitution,
            localInertiaDiagonal=inertia_diagonals[link_index + 1].tolist(),
            physicsClientId=client_id,
        )
        pybullet.addUserData(
            body_id,
            USER_DATA_PART,
            link_parts[link_index + 1],
            link_index,
            physicsClientId=client_id,
        )
    pybullet.addUserData(body_id, USER_DATA_OBJECT_NAME, object_name, physicsClientId=client_id)
    pybullet.addUserData(body_id, USER_DATA_CATEGORY, model.category, physicsClientId=client_id)

    T_object_inertial = np.eye(4)
    T_object_inertial[:3, :3] = Rotation.from_quat(inertial[0][1]).as_matrix()
    T_object_inertial[:3, 3] = inertial[0][0]
    log.debug(
        "loaded %s as body %d (%d links) in client %d", object_name, body_id, len(pieces), client_id
    )
    return LoadedObject(
        name=object_name,
        body_id=body_id,
        client_id=client_id,
        model=model,
        T_object_inertial=T_object_inertial,
        link_parts=link_parts,
        mass_kg=total_mass,
        friction=lateral_friction,
    )


def object_pose(loaded: LoadedObject) -> np.ndarray:
    """The object's current `T_world_object: (4, 4)` (PyBullet reports the inertial frame)."""
    position, orientation = pybullet.getBasePositionAndOrientation(
        loaded.body_id, physicsClientId=loaded.client_id
    )
    return pose_matrix(position, orientation) @ np.linalg.inv(loaded.T_object_inertial)


def set_object_pose(loaded: LoadedObject, T_world_object: np.ndarray) -> None:
    """Teleport the object to `T_world_object: (4, 4)` and stop it."""
    position, orientation = pose_tuple(np.asarray(T_world_object) @ loaded.T_object_inertial)
    pybullet.resetBasePositionAndOrientation(
        loaded.body_id, position, orientation, physicsClientId=loaded.client_id
    )
    pybullet.resetBaseVelocity(
        loaded.body_id, [0, 0, 0], [0, 0, 0], physicsClientId=loaded.client_id
    )


def load_table(client_id: int, top_z_m: float = TABLE.top_z_m) -> int:
    """The static table box with its top face at z = `top_z_m`, centred on the world origin."""
    half = [TABLE.size_x_m / 2, TABLE.size_y_m / 2, TABLE.thickness_m / 2]
    collision = pybullet.createCollisionShape(
        pybullet.GEOM_BOX, halfExtents=half, physicsClientId=client_id
    )
    visual = pybullet.createVisualShape(
        pybullet.GEOM_BOX,
        halfExtents=half,
        rgbaColor=[c / 255.0 for c in TABLE.colour_rgb] + [1.0],
        physicsClientId=client_id,
    )
    body_id = pybullet.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=collision,
        baseVisualShapeIndex=visual,
        basePosition=[0.0, 0.0, top_z_m - TABLE.thickness_m / 2],
        physicsClientId=client_id,
    )
    pybullet.changeDynamics(body_id, -1, lateralFriction=TABLE.friction, physicsClientId=client_id)
    pybullet.addUserData(body_id, USER_DATA_OBJECT_NAME, TABLE.name, physicsClientId=client_id)
    return body_id


def _user_data(body_id: int, key: str, link_index: int, client_id: int) -> str | None:
    data_id = pybullet.getUserDataId(body_id, key, link_index, physicsClientId=client_id)
    if data_id is None or data_id < 0:
        return None
    value = pybullet.getUserData(data_id, physicsClientId=client_id)
    return value.decode() if isinstance(value, bytes) else value


def object_name_of_body(body_id: int, client_id: int) -> str | None:
    """The scene name of a body this package created ("table" for the table), else None."""
    if body_id < 0:
        return None
    return _user_data(body_id, USER_DATA_OBJECT_NAME, -1, client_id)


def part_name_of_link(body_id: int, link_index: int, client_id: int) -> str | None:
    """The part name of one link of an object body (`link_index` -1 is the base), else None."""
    if body_id < 0:
        return None
    return _user_data(body_id, USER_DATA_PART, link_index, client_id)
