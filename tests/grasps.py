"""Grasps built by hand for tests: known geometry, known outcome."""

from __future__ import annotations

import numpy as np
from lensdff.shared.messages import Grasp, Scene


def can_wrap(scene: Scene, offset_world: np.ndarray | None = None) -> Grasp:
    """A cylindrical wrap built by hand: palm against the can's side, fingers around it.

    Palm frame: x toward the can's axis, y along the axis (thumb side down), z along the
    fingers; the can's axis sits 36 mm in front of the palm and 55 mm toward the fingers.
    """
    can = scene.objects[0]
    centre = can.T_world_object[:3, 3] + np.array([0.0, 0.0, 0.06])
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
    z = np.cross(x, y)
    T_world_palm = np.eye(4)
    T_world_palm[:3, :3] = np.stack([x, y, z], axis=1)
    T_world_palm[:3, 3] = centre - 0.036 * x - 0.055 * z
    if offset_world is not None:
        T_world_palm[:3, 3] += offset_world
    target = np.zeros(15)
    target[0:3] = 0.25, 1.4, 1.1  # thumb: abduct, then curl opposite the fingers
    for finger in range(1, 5):
        target[3 * finger + 1 : 3 * finger + 3] = 1.3, 1.0
    return Grasp(
        primitive="cylindrical",
        T_world_palm=T_world_palm,
        joints_pre_rad=np.zeros(15),
        joints_target_rad=target,
    )
