"""The 24-D grasp vector of the paper: g = [joints (15), translation (3), rotation (6)].

g describes the palm grasp frame in world (T_world_palm, see `structure.py`) and the 15
joint values (radians, `params.JOINT_NAMES` order). The rotation uses the continuous 6D
representation of Zhou et al. 2019: the first two *columns* of R (R[:, 0] then R[:, 1]),
mapped back to a rotation by Gram-Schmidt:

    b1 = a1 / |a1|,  b2 = (a2 - (b1 . a2) b1) / |a2 - (b1 . a2) b1|,  b3 = b1 x b2,
    R = [b1 b2 b3]

Every 6D vector (not only exact ones) gives a valid rotation, which is why an optimiser can
update it freely. (PyTorch3D's `matrix_to_rotation_6d` takes the first two *rows*; this
module uses columns, as in the paper's reference.)

The torch functions are batched over any leading dimensions and differentiable; the
`_np` functions are the same maps in NumPy.
"""

from __future__ import annotations

import numpy as np
import torch
from lensdff.shared.messages import NUM_HAND_JOINTS

GRASP_DIM = NUM_HAND_JOINTS + 3 + 6  # 24
JOINTS = slice(0, NUM_HAND_JOINTS)
TRANSLATION = slice(NUM_HAND_JOINTS, NUM_HAND_JOINTS + 3)
ROTATION_6D = slice(NUM_HAND_JOINTS + 3, GRASP_DIM)
_NORM_FLOOR = 1e-12  # keeps Gram-Schmidt finite (and its gradient defined) for degenerate input


# ---- torch ------------------------------------------------------------------------------
def rotation_6d_from_matrix(rotation: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) -> (..., 6): the first column of R, then the second."""
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)


def matrix_from_rotation_6d(rotation_6d: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> R (..., 3, 3) by Gram-Schmidt (module docstring)."""
    a1, a2 = rotation_6d[..., :3], rotation_6d[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(_NORM_FLOOR)
    a2_orth = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    b2 = a2_orth / a2_orth.norm(dim=-1, keepdim=True).clamp_min(_NORM_FLOOR)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def pack_grasp(
    joints: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor
) -> torch.Tensor:
    """joints (..., 15), R_world_palm (..., 3, 3), t_world_palm (..., 3) -> g (..., 24)."""
    return torch.cat([joints, translation, rotation_6d_from_matrix(rotation)], dim=-1)


def unpack_grasp(grasp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """g (..., 24) -> joints (..., 15), R_world_palm (..., 3, 3), t_world_palm (..., 3)."""
    _check_dim(grasp.shape)
    return (
        grasp[..., JOINTS],
        matrix_from_rotation_6d(grasp[..., ROTATION_6D]),
        grasp[..., TRANSLATION],
    )


def grasp_from_pose(joints: torch.Tensor, T_world_palm: torch.Tensor) -> torch.Tensor:
    """joints (..., 15), T_world_palm (..., 4, 4) -> g (..., 24)."""
    return pack_grasp(joints, T_world_palm[..., :3, :3], T_world_palm[..., :3, 3])


def pose_from_grasp(grasp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """g (..., 24) -> joints (..., 15), T_world_palm (..., 4, 4)."""
    joints, rotation, translation = unpack_grasp(grasp)
    top = torch.cat([rotation, translation[..., None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return joints, torch.cat([top, bottom], dim=-2)


# ---- numpy ------------------------------------------------------------------------------
def rotation_6d_from_matrix_np(rotation: np.ndarray) -> np.ndarray:
    """R (..., 3, 3) -> (..., 6), as `rotation_6d_from_matrix`."""
    rotation = np.asarray(rotation)
    return np.concatenate([rotation[..., :, 0], rotation[..., :, 1]], axis=-1)


def matrix_from_rotation_6d_np(rotation_6d: np.ndarray) -> np.ndarray:
    """(..., 6) -> R (..., 3, 3), as `matrix_from_rotation_6d`."""
    rotation_6d = np.asarray(rotation_6d, dtype=float)
    a1, a2 = rotation_6d[..., :3], rotation_6d[..., 3:]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _NORM_FLOOR)
    a2_orth = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2_orth / np.maximum(np.linalg.norm(a2_orth, axis=-1, keepdims=True), _NORM_FLOOR)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def pack_grasp_np(joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """joints (..., 15), R_world_palm (..., 3, 3), t_world_palm (..., 3) -> g (..., 24)."""
    return np.concatenate(
        [
            np.asarray(joints, float),
            np.asarray(translation, float),
            rotation_6d_from_matrix_np(rotation),
        ],
        axis=-1,
    )


def unpack_grasp_np(grasp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """g (..., 24) -> joints (..., 15), R_world_palm (..., 3, 3), t_world_palm (..., 3)."""
    grasp = np.asarray(grasp, dtype=float)
    _check_dim(grasp.shape)
    return (
        grasp[..., JOINTS],
        matrix_from_rotation_6d_np(grasp[..., ROTATION_6D]),
        grasp[..., TRANSLATION],
    )


def grasp_from_pose_np(joints: np.ndarray, T_world_palm: np.ndarray) -> np.ndarray:
    """joints (..., 15), T_world_palm (..., 4, 4) -> g (..., 24)."""
    T_world_palm = np.asarray(T_world_palm, dtype=float)
    return pack_grasp_np(joints, T_world_palm[..., :3, :3], T_world_palm[..., :3, 3])


def pose_from_grasp_np(grasp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g (..., 24) -> joints (..., 15), T_world_palm (..., 4, 4)."""
    joints, rotation, translation = unpack_grasp_np(grasp)
    T_world_palm = np.zeros(rotation.shape[:-2] + (4, 4))
    T_world_palm[..., :3, :3] = rotation
    T_world_palm[..., :3, 3] = translation
    T_world_palm[..., 3, 3] = 1.0
    return joints, T_world_palm


def _check_dim(shape: tuple[int, ...] | torch.Size) -> None:
    if len(shape) == 0 or shape[-1] != GRASP_DIM:
        raise ValueError(
            f"a grasp vector has {GRASP_DIM} values in its last axis, got {tuple(shape)}"
        )
