"""Differentiable batched forward kinematics of the hand in PyTorch.

Two implementations of the same map `joints (B, 15) -> T_base_link (B, L, 4, 4)`, both built
from `structure.JOINTS` (the table the URDF is written from):

- `HandKinematics`: our own. The five fingers have the same chain, so it poses all five at
  once, one tree level at a time (5 levels: j0, j1, j2, j3, tip), with the joint rotation in
  closed form (Rodrigues, R(a, q) = I + sin q [a]x + (1 - cos q) [a]x^2, folded into the
  constant joint origin, so a joint's 4x4 transform is three elementwise ops). This is the
  one the rest of the code uses: `benchmarks/fk.py` measures it about 3x faster than
  pytorch-kinematics at the optimiser's batch size, forward and backward.
- `PkHandKinematics`: pytorch-kinematics on the generated URDF, kept as the independent
  cross-check (`tests/hand`) and for the benchmark. pytorch-kinematics does not apply
  `<mimic>`, so the 15 DoF are expanded to 20 joint values first.

Link order is `params.LINK_NAMES` (palm first, then per finger base, proximal, medial,
distal, tip); the palm's pose is the identity (its frame is the hand base frame).
"""

from __future__ import annotations

import functools
import logging

import numpy as np
import torch
from lensdff.shared.hand.params import (
    FINGERTIP_LINK_INDEX,
    LINK_NAMES,
    NUM_FINGERS,
    NUM_HAND_JOINTS,
    URDF_JOINT_NAMES,
    expand_joints_torch,
)
from lensdff.shared.hand.structure import JOINTS, LINK_INDEX, T_PALM_BASE, link_origin_transform
from lensdff.shared.hand.urdf import hand_urdf

logger = logging.getLogger(__name__)


def _skew(axis: np.ndarray) -> np.ndarray:
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _check_joints(joints: torch.Tensor) -> None:
    if joints.ndim != 2 or joints.shape[-1] != NUM_HAND_JOINTS:
        raise ValueError(
            f"joints must have shape (B, {NUM_HAND_JOINTS}), got {tuple(joints.shape)}"
        )


class HandKinematics:
    """Our batched FK; holds the constant tensors for one dtype and device."""

    def __init__(self, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"):
        self.dtype = dtype
        self.device = torch.device(device)
        by_parent: dict[str, list] = {}
        for joint in JOINTS:
            by_parent.setdefault(joint.parent, []).append(joint)
        # Group the tree into levels of five sibling joints (one per finger) that share a
        # structure; level k's parents are level k-1's children.
        levels = []
        frontier = [joint for joint in JOINTS if joint.parent == LINK_NAMES[0]]
        while frontier:
            if len(frontier) != NUM_FINGERS:
                raise RuntimeError("the hand tree is not five identical chains")
            levels.append(frontier)
            frontier = [child for joint in frontier for child in by_parent.get(joint.child, [])]
        self.num_levels = len(levels)

        # The child pose of joint j at angle q in its parent's frame, T_origin @ Rot(a, q),
        # written as A0 + sin q A1 + (1 - cos q) A2 with constant 4x4 A0, A1, A2 (Rodrigues:
        # Rot = I + sin q [a]x + (1 - cos q) [a]x^2), so that all 25 joint transforms come
        # from three elementwise ops. Shapes (levels, F, 4, 4).
        a0 = np.zeros((self.num_levels, NUM_FINGERS, 4, 4))
        a1, a2 = np.zeros_like(a0), np.zeros_like(a0)
        slots = np.zeros((self.num_levels, NUM_FINGERS), dtype=np.int64)
        for k, level in enumerate(levels):
            for f, joint in enumerate(level):
                origin = link_origin_transform(joint)
                skew = _skew(np.asarray(joint.axis) / np.linalg.norm(joint.axis))
                a0[k, f] = origin
                a1[k, f, :3, :3] = origin[:3, :3] @ skew
                a2[k, f, :3, :3] = origin[:3, :3] @ skew @ skew
                # Which of the 20 URDF joint values turns it; fixed joints read a zero.
                slots[k, f] = (
                    len(URDF_JOINT_NAMES) if joint.urdf_index is None else joint.urdf_index
                )
        self._a0, self._a1, self._a2 = (
            torch.tensor(a, dtype=dtype, device=self.device) for a in (a0, a1, a2)
        )
        self._slots = torch.tensor(slots.reshape(-1), device=self.device)
        # Output order: level-major (level, finger) -> LINK_NAMES order (finger, level).
        order = [LINK_INDEX[joint.child] for level in levels for joint in level]
        if sorted(order) != list(range(1, len(LINK_NAMES))):
            raise RuntimeError("the hand tree's links do not match LINK_NAMES")
        self._to_link_order = torch.tensor(np.argsort(np.asarray(order)), device=self.device)
        self._palm = torch.eye(4, dtype=dtype, device=self.device)

    def forward(self, joints: torch.Tensor) -> torch.Tensor:
        """joints (B, 15) rad -> T_base_link (B, L, 4, 4), links in LINK_NAMES order."""
        _check_joints(joints)
        batch = joints.shape[0]
        # 20 URDF values plus a constant 0 that fixed joints read.
        values = torch.cat([expand_joints_torch(joints), joints.new_zeros(batch, 1)], dim=-1)
        angle = values.to(self.dtype).index_select(1, self._slots)
        angle = angle.reshape(batch, self.num_levels, NUM_FINGERS, 1, 1)
        local = self._a0 + torch.sin(angle) * self._a1 + (1.0 - torch.cos(angle)) * self._a2
        pose = local[:, 0]  # level 0 hangs off the palm, whose frame is the base frame
        poses = [pose]
        for k in range(1, self.num_levels):
            pose = pose @ local[:, k]
            poses.append(pose)
        fingers = (
            torch.stack(poses, 1).reshape(batch, -1, 4, 4).index_select(1, self._to_link_order)
        )
        return torch.cat([self._palm.expand(batch, 1, 4, 4), fingers], dim=1)

    __call__ = forward

    def rotations_positions(self, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """joints (B, 15) rad -> R_base_link (B, L, 3, 3), p_base_link (B, L, 3)."""
        poses = self.forward(joints)
        return poses[..., :3, :3], poses[..., :3, 3]

    def fingertips_base(self, joints: torch.Tensor) -> torch.Tensor:
        """joints (B, 15) -> fingertip positions (B, 5, 3) in the hand base frame, thumb first."""
        _, position = self.rotations_positions(joints)
        return position[:, list(FINGERTIP_LINK_INDEX)]


class PkHandKinematics:
    """pytorch-kinematics FK of the generated URDF, same interface as `HandKinematics`."""

    def __init__(self, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"):
        self.dtype = dtype
        self.device = torch.device(device)
        import pytorch_kinematics  # imported here: it takes most of a second to import

        # Its URDF parser reports each PyBullet extension tag (<contact>) on stderr; those
        # tags are meant for PyBullet, so route the reports to debug logging while parsing.
        reflection = pytorch_kinematics.urdf_parser_py.xml_reflection.core
        report = reflection.on_error
        reflection.on_error = logger.debug
        try:
            chain = pytorch_kinematics.build_chain_from_urdf(hand_urdf())
        finally:
            reflection.on_error = report
        self.chain = chain.to(dtype=dtype, device=self.device)
        pk_names = self.chain.get_joint_parameter_names()
        if sorted(pk_names) != sorted(URDF_JOINT_NAMES):
            raise RuntimeError(f"pytorch-kinematics parsed joints {pk_names}")
        # pytorch-kinematics wants the 20 values in its own joint order.
        self._to_pk = torch.as_tensor(
            [URDF_JOINT_NAMES.index(n) for n in pk_names], device=self.device
        )

    def forward(self, joints: torch.Tensor) -> torch.Tensor:
        _check_joints(joints)
        values = expand_joints_torch(joints.to(self.dtype))[:, self._to_pk]
        frames = self.chain.forward_kinematics(values)
        return torch.stack([frames[name].get_matrix() for name in LINK_NAMES], dim=1)

    __call__ = forward


@functools.lru_cache(maxsize=16)
def hand_kinematics(dtype: torch.dtype = torch.float32, device: str = "cpu") -> HandKinematics:
    """The shared `HandKinematics` for a dtype and device (built once)."""
    return HandKinematics(dtype, device)


def forward_kinematics(joints: torch.Tensor) -> torch.Tensor:
    """joints (B, 15) rad -> T_base_link (B, L, 4, 4) in LINK_NAMES order, differentiable."""
    return hand_kinematics(joints.dtype, str(joints.device))(joints)


def palm_to_base_torch(T_world_palm: torch.Tensor) -> torch.Tensor:
    """T_world_palm (B, 4, 4) -> T_world_base (B, 4, 4)."""
    constant = torch.tensor(T_PALM_BASE, dtype=T_world_palm.dtype, device=T_world_palm.device)
    return T_world_palm @ constant


def link_poses_world(joints: torch.Tensor, T_world_palm: torch.Tensor) -> torch.Tensor:
    """joints (B, 15), T_world_palm (B, 4, 4) -> T_world_link (B, L, 4, 4)."""
    return palm_to_base_torch(T_world_palm)[:, None] @ forward_kinematics(joints)
