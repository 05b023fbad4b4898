"""Scenes: deterministic for a seed, objects settled on the table, rebuilt faithfully."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest
from lensdff.shared import codec
from lensdff.shared.messages import ObserveRequest, Scene
from lensdff.shared.sim.config import PLACEMENT, TABLE
from lensdff.shared.sim.objects import ObjectLibraryError
from lensdff.shared.sim.scene import (
    SceneError,
    build_world,
    direct_client,
    make_scene,
    scene_object,
)


def same_scene(a: Scene, b: Scene) -> bool:
    if (a.scene_id, a.seed, a.table_height_m, len(a.objects)) != (
        b.scene_id,
        b.seed,
        b.table_height_m,
        len(b.objects),
    ):
        return False
    return all(
        (x.name, x.category, x.seed, x.mass_kg, x.friction)
        == (y.name, y.category, y.seed, y.mass_kg, y.friction)
        and np.array_equal(x.T_world_object, y.T_world_object)
        for x, y in zip(a.objects, b.objects, strict=True)
    )


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene(11, ["cup", "soup", "hammer"])


def test_same_seed_same_scene_other_seed_other_scene():
    first, again = make_scene(4), make_scene(4)
    assert same_scene(first, again)
    assert len(first.objects) == 3
    assert len({item.category for item in first.objects}) == 3
    assert not same_scene(first, make_scene(5))


def test_names_and_aliases_choose_the_objects(scene):
    assert [item.category for item in scene.objects] == ["mug", "soup can", "hammer"]
    assert [item.name for item in scene.objects] == ["mug", "soup can", "hammer"]
    assert scene.table_height_m == TABLE.top_z_m
    twice = make_scene(2, ["mug", "mug"])
    assert [item.name for item in twice.objects] == ["mug", "mug 2"]
    assert scene_object(scene, "cup").name == "mug"
    with pytest.raises(SceneError, match="ambiguous"):
        scene_object(twice, "coffee mug")
    with pytest.raises(SceneError, match="has no object"):
        scene_object(scene, "banana")


def test_objects_rest_upright_on_the_table_inside_the_region(scene):
    for item in scene.objects:
        T = item.T_world_object
        assert abs(T[2, 3] - TABLE.top_z_m) < 0.003  # base on the table top
        assert T[2, 2] > np.cos(np.radians(8.0))  # canonical poses are stable: still upright
        assert (
            abs(T[0, 3]) <= PLACEMENT.region_half_x_m and abs(T[1, 3]) <= PLACEMENT.region_half_y_m
        )


def test_rebuilt_world_is_at_rest_and_objects_do_not_overlap(scene):
    with direct_client() as client:
        world = build_world(scene, client)
        assert set(world.objects) == {"mug", "soup can", "hammer"}
        assert world.object_name(world.table_body_id) == TABLE.name
        for _ in range(240):
            pybullet.stepSimulation(physicsClientId=client)
        for item in scene.objects:
            moved = world.poses()[item.name][:3, 3] - item.T_world_object[:3, 3]
            assert np.linalg.norm(moved) < 0.002, item.name
        bodies = [loaded.body_id for loaded in world.objects.values()]
        for i, a in enumerate(bodies):
            for b in bodies[i + 1 :]:
                contacts = pybullet.getClosestPoints(a, b, 0.0, physicsClientId=client)
                assert all(contact[8] > -0.002 for contact in contacts)


def test_rebuilding_twice_in_one_client_resets_it(scene):
    with direct_client() as client:
        build_world(scene, client)
        build_world(scene, client)
        assert pybullet.getNumBodies(physicsClientId=client) == 1 + len(scene.objects)


def test_scene_travels_through_the_wire_codec(scene):
    payload, _ = codec.encode(ObserveRequest(scene=scene, view_set="demo", target="mug"))
    decoded = codec.decode(payload, ObserveRequest)
    assert same_scene(decoded.scene, scene)


def test_bad_requests_are_typed():
    with pytest.raises(ObjectLibraryError):
        make_scene(0, ["mug", "unicorn"])
    with pytest.raises(SceneError):
        make_scene(0, [])
    with pytest.raises(SceneError):
        make_scene(0, n_objects=0)
    with pytest.raises(SceneError, match="could not place"):
        make_scene(0, ["frying pan", "dustpan", "cracker box", "pitcher", "hammer", "bowl"])
