"""The points of a view the collision penalty keeps the hand clear of."""

from __future__ import annotations

import numpy as np
from lensdff.planner.obstacles import obstacle_points
from lensdff.shared.geometry import backproject
from lensdff.shared.messages import Observation


def top_down_view() -> Observation:
    """A camera 1 m above a table at z = 0 looking straight down, two 10 cm tall blocks
    on the table: the left one (columns 20-39) and the right one (columns 80-99)."""
    H, W = 60, 120
    depth = np.ones((H, W), dtype=np.float32)
    depth[20:40, 20:40] = 0.9
    depth[20:40, 80:100] = 0.9
    K = np.array([[100.0, 0.0, W / 2], [0.0, 100.0, H / 2], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]  # optical axis down
    T[2, 3] = 1.0
    return Observation(rgb=np.zeros((H, W, 3), np.uint8), depth_m=depth, K=K, T_world_camera=T)


def test_obstacles_are_the_other_objects_not_the_table_or_the_target() -> None:
    view = top_down_view()
    points, uv = backproject(view.depth_m, view.K, view.T_world_camera)
    left = (uv[:, 0] >= 20) & (uv[:, 0] < 40) & (uv[:, 1] >= 20) & (uv[:, 1] < 40)
    target = points[left]
    obstacles = obstacle_points(view, target, table_z=0.0)
    assert obstacles.dtype == np.float32 and obstacles.shape[1] == 3 and len(obstacles) > 0
    np.testing.assert_allclose(obstacles[:, 2], 0.1, atol=1e-4)  # the block tops only
    right_x = points[(uv[:, 0] >= 80) & (uv[:, 0] < 100), 0]
    assert obstacles[:, 0].min() >= right_x.min() - 1e-6  # nothing of the left block
    # Without a table height the table is an obstacle too.
    assert (obstacle_points(view, target, table_z=None)[:, 2] < 0.01).any()


def test_no_target_points_no_obstacles() -> None:
    assert obstacle_points(top_down_view(), np.zeros((0, 3)), table_z=0.0).shape == (0, 3)
