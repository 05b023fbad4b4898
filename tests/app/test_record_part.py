"""Where the simulated expert searches a demo grasp when the prompt names a part
(`record.named_part_surface`)."""

import numpy as np
import pybullet
import pytest
from lensdff.app.record import named_part_surface
from lensdff.shared.sim.objects.library import default_library
from lensdff.shared.sim.scene import build_world, direct_client, make_scene, scene_object


@pytest.fixture(scope="module")
def mug_scene():
    return make_scene(1000, ["mug", "water bottle"])


def _distances_to(points_world: np.ndarray, loaded, part: str, client_id: int) -> np.ndarray:
    """Signed distance of each point (a tiny probe sphere) to the links of one part."""
    links = [k - 1 for k, name in enumerate(loaded.link_parts) if name == part]
    shape = pybullet.createCollisionShape(
        pybullet.GEOM_SPHERE, radius=1e-4, physicsClientId=client_id
    )
    probe = pybullet.createMultiBody(0, shape, physicsClientId=client_id)
    out = []
    for point in points_world:
        pybullet.resetBasePositionAndOrientation(
            probe, point.tolist(), [0, 0, 0, 1], physicsClientId=client_id
        )
        found = [
            c[8]
            for link in links
            for c in pybullet.getClosestPoints(
                probe, loaded.body_id, 0.2, linkIndexB=link, physicsClientId=client_id
            )
        ]
        out.append(min(found))
    return np.array(out)


def test_handle_prompt_gives_points_on_the_handle_not_the_body(mug_scene) -> None:
    part = named_part_surface(mug_scene, "mug", "the handle of a mug", 600)
    assert part is not None
    points, normals = part
    assert points.shape == normals.shape and points.shape[1] == 3
    assert points.dtype == np.float32 and normals.dtype == np.float32
    assert 400 < len(points) <= 600  # some fall inside the body where the two meet
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    with direct_client() as client_id:
        world = build_world(mug_scene, client_id)
        loaded = world.objects["mug"]
        sample = points[::10]
        to_handle = _distances_to(sample, loaded, "handle", client_id)
        to_body = _distances_to(sample, loaded, "body", client_id)
    assert np.all(np.abs(to_handle) < 0.004), to_handle.max()  # on the handle's surface
    assert np.median(to_body) > 0.01  # and mostly away from the body


def test_part_points_follow_the_object_pose_and_are_outward(mug_scene) -> None:
    points, normals = named_part_surface(mug_scene, "mug", "The handle of a mug.", 400)
    item = scene_object(mug_scene, "mug")
    T = np.asarray(item.T_world_object)
    centre_object = (points - T[:3, 3]) @ T[:3, :3]  # back in the object frame
    model = default_library().build(item.category, item.seed)
    handle = model.part("handle")
    lo = np.min([p.bounds[0] for p in handle.pieces], axis=0)
    hi = np.max([p.bounds[1] for p in handle.pieces], axis=0)
    assert np.all(centre_object >= lo - 1e-4) and np.all(centre_object <= hi + 1e-4)
    # Outward: stepping 5 mm along the normal leaves the handle's bounding box more
    # often than stepping inward does.
    out_step = centre_object + 0.005 * (normals @ T[:3, :3])
    in_step = centre_object - 0.005 * (normals @ T[:3, :3])
    inside_box = lambda q: np.all((q >= lo) & (q <= hi), axis=1)  # noqa: E731
    assert inside_box(in_step).mean() > inside_box(out_step).mean()


def test_object_prompts_name_no_part_and_seeds_repeat(mug_scene) -> None:
    assert named_part_surface(mug_scene, "mug", "a mug") is None
    assert named_part_surface(mug_scene, "mug", "the handle of a pitcher") is None
    a = named_part_surface(mug_scene, "mug", "the handle of a mug", 300, seed=3)
    b = named_part_surface(mug_scene, "mug", "the handle of a mug", 300, seed=3)
    c = named_part_surface(mug_scene, "mug", "the handle of a mug", 300, seed=4)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
