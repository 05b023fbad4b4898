"""The simulated world: an object library, table scenes and RGB-D rendering in PyBullet.

Frames and units: the world frame is the table frame (z up, metres) with the table top at
z = `TABLE.top_z_m` = 0 and the robot on the -x side; an object frame has its base at z = 0
and its bounding box centred on the z axis; cameras use the OpenCV convention. Every
PyBullet call names its client, so clients in parallel threads or processes never mix.

    scene = make_scene(seed=3, object_names=["mug", "soup can", "hammer"])
    views = observe(scene, demo_views(scene, "mug"))  # four Observations of the mug

Ground-truth masks (`render_ground_truth_mask`) are for tests and metrics only.
"""

from lensdff.shared.sim.bullet import (
    LoadedObject,
    load_object,
    load_table,
    object_name_of_body,
    object_pose,
    part_name_of_link,
    set_object_pose,
)
from lensdff.shared.sim.camera import (
    CameraIntrinsics,
    DepthNoise,
    GroundTruthMask,
    K_from_projection_matrix,
    T_world_camera_from_view_matrix,
    demo_views,
    depth_buffer_to_depth_m,
    look_at,
    observe,
    orbit_view,
    projection_matrix_from_K,
    render_ground_truth_mask,
    render_observation,
    test_views,
    view_matrix_from_T_world_camera,
)
from lensdff.shared.sim.config import CAMERA, PHYSICS, PLACEMENT, TABLE, VIEWS
from lensdff.shared.sim.objects import (
    ObjectCategory,
    ObjectLibrary,
    ObjectLibraryError,
    ObjectModel,
    ObjectPart,
    PartSpec,
    default_library,
)
from lensdff.shared.sim.scene import (
    SceneError,
    SimWorld,
    build_world,
    configure_physics,
    direct_client,
    make_scene,
    scene_object,
    settle,
)

__all__ = [
    "CAMERA",
    "PHYSICS",
    "PLACEMENT",
    "TABLE",
    "VIEWS",
    "CameraIntrinsics",
    "DepthNoise",
    "GroundTruthMask",
    "K_from_projection_matrix",
    "LoadedObject",
    "ObjectCategory",
    "ObjectLibrary",
    "ObjectLibraryError",
    "ObjectModel",
    "ObjectPart",
    "PartSpec",
    "SceneError",
    "SimWorld",
    "T_world_camera_from_view_matrix",
    "build_world",
    "configure_physics",
    "default_library",
    "demo_views",
    "depth_buffer_to_depth_m",
    "direct_client",
    "load_object",
    "load_table",
    "look_at",
    "make_scene",
    "object_name_of_body",
    "object_pose",
    "observe",
    "orbit_view",
    "part_name_of_link",
    "projection_matrix_from_K",
    "render_ground_truth_mask",
    "render_observation",
    "scene_object",
    "set_object_pose",
    "settle",
    "test_views",
    "view_matrix_from_T_world_camera",
]
