"""The hand as the optimiser sees it: joints + palm pose -> posed links and surface points.

A grasp is (joints (B, 15), T_world_palm (B, 4, 4)); everything here is batched and
differentiable in both. The hand base frame in world is T_world_palm @ T_PALM_BASE.
"""

from __future__ import annotations

import functools

import torch
from lensdff.shared.hand.kinematics import HandKinematics
from lensdff.shared.hand.params import FINGERTIP_LINK_INDEX
from lensdff.shared.hand.structure import T_PALM_BASE
from lensdff.shared.hand.surface import DEFAULT_NUM_POINTS, pose_points, sample_surface_points


class HandModel:
    """Forward kinematics, surface points and palm frame as tensors of one dtype/device."""

    def __init__(
        self,
        num_points: int = DEFAULT_NUM_POINTS,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ):
        self.dtype = dtype
        self.device = torch.device(device)
        self.kinematics = HandKinematics(dtype, self.device)
        surface = sample_surface_points(num_points, seed)
        self.points_link = torch.tensor(surface.points_link, dtype=dtype, device=self.device)
        self.link_index = torch.tensor(surface.link_index, device=self.device)  # (N,)
        self.T_palm_base = torch.tensor(T_PALM_BASE, dtype=dtype, device=self.device)
        self._tips = torch.tensor(FINGERTIP_LINK_INDEX, device=self.device)

    @property
    def num_points(self) -> int:
        return int(self.points_link.shape[0])

    def base_in_world(self, T_world_palm: torch.Tensor) -> torch.Tensor:
        """T_world_palm (B, 4, 4) -> T_world_base (B, 4, 4)."""
        return T_world_palm @ self.T_palm_base

    def link_poses_world(self, joints: torch.Tensor, T_world_palm: torch.Tensor) -> torch.Tensor:
        """joints (B, 15), T_world_palm (B, 4, 4) -> T_world_link (B, L, 4, 4)."""
        return self.base_in_world(T_world_palm)[:, None] @ self.kinematics(joints)

    def surface_points_base(self, joints: torch.Tensor) -> torch.Tensor:
        """joints (B, 15) -> surface points (B, N, 3) in the hand base frame."""
        rotation, position = self.kinematics.rotations_positions(joints)
        return pose_points(rotation, position, self.points_link, self.link_index)

    def surface_points_world(
        self, joints: torch.Tensor, T_world_palm: torch.Tensor
    ) -> torch.Tensor:
        """joints (B, 15), T_world_palm (B, 4, 4) -> points_world (B, N, 3); point i lies on
        link `link_index[i]`."""
        return _to_world(self.base_in_world(T_world_palm), self.surface_points_base(joints))

    def fingertips_world(self, joints: torch.Tensor, T_world_palm: torch.Tensor) -> torch.Tensor:
        """joints (B, 15), T_world_palm (B, 4, 4) -> fingertips (B, 5, 3), thumb first."""
        _, position = self.kinematics.rotations_positions(joints)
        return _to_world(self.base_in_world(T_world_palm), position[:, self._tips])


def _to_world(T_world_base: torch.Tensor, points_base: torch.Tensor) -> torch.Tensor:
    """T (B, 4, 4), points (B, N, 3) -> (B, N, 3)."""
    return points_base @ T_world_base[:, :3, :3].transpose(1, 2) + T_world_base[:, None, :3, 3]


@functools.lru_cache(maxsize=8)
def hand_model(
    num_points: int = DEFAULT_NUM_POINTS,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    device: str = "cpu",
) -> HandModel:
    """A shared `HandModel` per configuration (built once)."""
    return HandModel(num_points, seed, dtype, device)


def hand_points_world(
    joints: torch.Tensor, T_world_palm: torch.Tensor, num_points: int = DEFAULT_NUM_POINTS
) -> torch.Tensor:
    """joints (B, 15), T_world_palm (B, 4, 4) -> hand surface points_world (B, N, 3).

    The default-seed points; `hand_model(num_points).link_index` says which link each is on.
    """
    model = hand_model(num_points, 0, joints.dtype, str(joints.device))
    return model.surface_points_world(joints, T_world_palm)
