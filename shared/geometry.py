"""Geometry shared by the services: depth images to world points, voxel grids.

Frames and shapes: the camera frame is OpenCV's (x right, y down, z forward, metres);
`T_world_camera: (4, 4)` maps camera points to world points; `K: (3, 3)` pinhole
intrinsics in pixels; `depth_m: (H, W) float32` metres along the optical axis (0, NaN or
inf = no return); pixel `uv` = (column, row).
"""

from __future__ import annotations

import numpy as np


def backproject(
    depth_m: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels to world points: `points_world (M, 3) float32`, `uv (M, 2) int32`.

    Valid = finite depth > 0. Rows follow raster order (row by row, left to right). The
    pinhole model without skew: `x = (u - cx) z / fx`, `y = (v - cy) z / fy` in the OpenCV
    camera frame, then `p_world = T_world_camera @ p_camera`.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[v, u]
    K = np.asarray(K, dtype=np.float64)
    x = (u.astype(np.float32) - np.float32(K[0, 2])) * (z / np.float32(K[0, 0]))
    y = (v.astype(np.float32) - np.float32(K[1, 2])) * (z / np.float32(K[1, 1]))
    R = np.asarray(T_world_camera[:3, :3], dtype=np.float32)
    t = np.asarray(T_world_camera[:3, 3], dtype=np.float32)
    # Column by column rather than `points @ R.T`: a threaded BLAS call on a busy machine
    # took 100 ms here against 5 ms for these element-wise loops.
    points_world = np.empty((len(z), 3), dtype=np.float32)
    for i in range(3):
        column = points_world[:, i]
        np.multiply(x, R[i, 0], out=column)
        column += y * R[i, 1]
        column += z * R[i, 2]
        column += t[i]
    return points_world.astype(np.float32, copy=False), np.stack([u, v], axis=1).astype(np.int32)


def voxel_indices(points: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Which voxel each point falls in: `inverse (N,) int64` into `n_voxels`, and the
    first point of each voxel `first (V,) int64` (voxels ordered by their grid key)."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, first, inverse = np.unique(packed, return_index=True, return_inverse=True)
    return inverse.ravel(), first
