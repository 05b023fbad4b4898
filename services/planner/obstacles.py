"""What else a view shows: the points the hand must keep clear of besides the table.

The planner's collision penalty (`PlannerConfig.use_collision`) reads these: the view's
depth back-projected to world points, less the table (points within `table_margin_m` of
the table plane or below it), less the target (points within `target_margin_m` of its
cloud, which the hand is meant to touch), on a voxel grid. Only surfaces the camera saw:
the far side of a neighbour is unknown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lensdff.shared.geometry import backproject, voxel_indices
from lensdff.shared.messages import Observation
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class ObstacleConfig:
    table_margin_m: float = 0.01  # above the table plane by less: the table itself
    target_margin_m: float = 0.015  # this close to the target's cloud: the target
    voxel_m: float = 0.005  # one point per voxel of this edge
    max_range_m: float = 0.5  # farther from the target's centre: not near the hand


def obstacle_points(
    observation: Observation,
    target_points_world: np.ndarray,
    table_z: float | None,
    config: ObstacleConfig = ObstacleConfig(),
) -> np.ndarray:
    """`(S, 3) float32` world points of everything in `observation` but the table and
    the target, whose cloud is `target_points_world (N, 3)`; world z up."""
    points, _ = backproject(observation.depth_m, observation.K, observation.T_world_camera)
    target = np.asarray(target_points_world, dtype=np.float64)
    if len(points) == 0 or len(target) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    near = np.linalg.norm(points - target.mean(axis=0), axis=1) < config.max_range_m
    points = points[near]
    if table_z is not None:
        points = points[points[:, 2] > table_z + config.table_margin_m]
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    distance, _ = cKDTree(target).query(points, k=1)
    points = points[distance > config.target_margin_m]
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    _, first = voxel_indices(points, config.voxel_m)
    return points[first].astype(np.float32)
