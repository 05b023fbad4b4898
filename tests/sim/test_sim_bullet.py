"""Objects in PyBullet: poses, names, mass, hollowness, resting, and explicit clients."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pybullet
import pytest
from lensdff.shared.sim.bullet import (
    load_object,
    load_table,
    object_name_of_body,
    object_pose,
    part_name_of_link,
    set_object_pose,
)
from lensdff.shared.sim.objects import ObjectLibrary
from lensdff.shared.sim.scene import configure_physics, direct_client
from scipy.spatial.transform import Rotation

LIBRARY = ObjectLibrary.builtin()
SIM_SOURCE = Path(__file__).resolve().parents[2] / "shared" / "sim"


def pose(x=0.0, y=0.0, z=0.0, yaw_deg=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def test_pose_names_parts_mass_and_friction_round_trip():
    mug = LIBRARY.build("mug", 2)
    with direct_client() as client:
        T = pose(0.1, -0.2, 0.3, 40.0)
        loaded = load_object(mug, client, T, name="my mug", friction=0.9)
        assert np.allclose(object_pose(loaded), T, atol=1e-9)
        moved = pose(-0.3, 0.1, 0.05, -75.0)
        set_object_pose(loaded, moved)
        assert np.allclose(object_pose(loaded), moved, atol=1e-9)

        assert object_name_of_body(loaded.body_id, client) == "my mug"
        n_links = pybullet.getNumJoints(loaded.body_id, physicsClientId=client)
        parts = [part_name_of_link(loaded.body_id, link, client) for link in range(-1, n_links)]
        assert set(parts) == {"body", "handle"}
        assert parts == list(loaded.link_parts)

        dynamics = [
            pybullet.getDynamicsInfo(loaded.body_id, k, physicsClientId=client)
            for k in range(-1, n_links)
        ]
        assert sum(info[0] for info in dynamics) == pytest.approx(mug.mass_kg)
        assert all(info[1] == pytest.approx(0.9) for info in dynamics)  # lateral friction
        assert object_name_of_body(12345, client) is None


def test_the_mug_collides_as_a_hollow_cup_not_its_hull():
    """A ray down the mug's axis meets the inside of the bottom, not a lid at the rim."""
    mug = LIBRARY.build("mug", 0)
    with direct_client() as client:
        loaded = load_object(mug, client, np.eye(4))
        body_radius = max(abs(v[1]) for _, piece in mug.pieces() for v in piece.vertices)
        axis_x = mug.bounds_m[0][0] + body_radius  # the body's axis (the handle is on +x)
        top = mug.extents_m[2]
        hit = pybullet.rayTest([axis_x, 0, top + 0.05], [axis_x, 0, -0.05], physicsClientId=client)[
            0
        ]
        assert hit[0] == loaded.body_id
        assert hit[3][2] == pytest.approx(0.008, abs=0.002)  # the bottom slab's top face


def test_every_category_rests_still_on_the_table():
    """Dropped 2 mm onto the table, each object stays put: the convex pieces are stable."""
    with direct_client() as client:
        configure_physics(client)
        plane = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=client)
        pybullet.createMultiBody(0, plane, physicsClientId=client)
        loaded = []
        for index, name in enumerate(LIBRARY.names()):
            T = pose(0.6 * (index % 6), 0.6 * (index // 6), 0.002, 30.0 * index)
            loaded.append((load_object(LIBRARY.build(name, index), client, T), T))
        for _ in range(240):
            pybullet.stepSimulation(physicsClientId=client)
        for item, T in loaded:
            now = object_pose(item)
            tilt_deg = np.degrees(np.arccos(np.clip(now[2, 2], -1.0, 1.0)))  # from z up
            assert np.linalg.norm(now[:2, 3] - T[:2, 3]) < 0.01, item.name
            assert tilt_deg < 8.0, item.name
            speed = np.linalg.norm(
                pybullet.getBaseVelocity(item.body_id, physicsClientId=client)[0]
            )
            assert speed < 0.01, item.name


def test_clients_do_not_share_bodies():
    with direct_client() as first, direct_client() as second:
        load_table(first)
        load_object(LIBRARY.build("soup can"), first, pose(z=0.001))
        assert pybullet.getNumBodies(physicsClientId=first) == 2
        assert pybullet.getNumBodies(physicsClientId=second) == 0


# PyBullet functions that take no client (they touch files, not a physics server).
CLIENTLESS = {"connect", "vhacd", "isNumpyEnabled"}


def test_every_pybullet_call_names_its_client():
    """Parallel clients stay apart only if no call falls back to the default client."""
    missing = []
    for path in sorted(SIM_SOURCE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "pybullet"
                and node.func.attr not in CLIENTLESS
                and not any(k.arg == "physicsClientId" for k in node.keywords)
            ):
                missing.append(f"{path.name}:{node.lineno} pybullet.{node.func.attr}")
    assert not missing, missing
