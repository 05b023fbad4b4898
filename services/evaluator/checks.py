"""Checks of a request that need no simulator: run in the service before any worker."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from lensdff.shared.errors import BadRequestError
from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_NAMES, JOINT_UPPER_RAD
from lensdff.shared.messages import Grasp, Scene


def check_grasps(grasps: Sequence[Grasp], tolerance_rad: float) -> None:
    """Joints within the hand's limits, give or take `tolerance_rad` (NaN, inf and
    non-rigid poses fail in the message)."""
    for index, grasp in enumerate(grasps):
        for field in ("joints_pre_rad", "joints_target_rad"):
            joints = np.asarray(getattr(grasp, field))
            low = joints < JOINT_LOWER_RAD - tolerance_rad
            high = joints > JOINT_UPPER_RAD + tolerance_rad
            if low.any() or high.any():
                bad = [JOINT_NAMES[i] for i in np.flatnonzero(low | high)]
                raise BadRequestError(
                    f"grasp {index}: {field} outside the hand's joint limits at "
                    f"{', '.join(bad)} (limits in docs/primitives.md)"
                )


def check_target(scene: Scene, target: str) -> None:
    """`target` is the name of one of the scene's objects."""
    names = [item.name for item in scene.objects]
    if target not in names:
        raise BadRequestError(
            f"target {target!r} is not in scene {scene.scene_id!r}; it has "
            f"{', '.join(names) or 'no objects'}"
        )
