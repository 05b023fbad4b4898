"""The hand points the energy reads, and the joints a planned grasp starts and closes to.

`HandPoints`: which hand-surface points the energy terms read for a primitive (the
fingers and the palm's inner face for E_feat, the whole hand for E_coll, docs/method.md)
and where they are, in the hand base frame and in the world, as a differentiable
function of the palm pose and the primitive command c (joints = clamp(offset + M c)).
A finger's points depend on the one command that drives it, so they are tabulated once
per primitive (`fk_table_steps`) and read by interpolation in the loop.

`opened_preshape` and `pushed_target`: a planned grasp's pre-shape and closing target
from its optimised joints, along the primitive's closing direction.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from lensdff.shared.hand.model import hand_model
from lensdff.shared.hand.params import (
    DOF_PER_FINGER,
    FINGER_LINK_SUFFIXES,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
)
from lensdff.shared.hand.primitives import joints_from_command, primitive_mapping
from lensdff.shared.hand.structure import PALM_ORIGIN_BASE_M
from lensdff.shared.hand.surface import pose_points

if TYPE_CHECKING:
    from lensdff.planner.config import PlannerConfig


def closing_direction(primitive: str) -> np.ndarray:
    """(15,) +1 / -1 where the primitive's command closes a joint that way, 0 if held."""
    return np.sign(primitive_mapping(primitive).mapping.sum(axis=1))


def pushed_target(primitive: str, joints: np.ndarray, push_rad: float) -> np.ndarray:
    """joints (..., 15) -> the closing target (..., 15): each joint a command moves goes
    `push_rad` further in its closing direction, clipped to the hand's limits."""
    closing = closing_direction(primitive)
    return np.clip(joints + push_rad * closing, JOINT_LOWER_RAD, JOINT_UPPER_RAD)


def opened_preshape(primitive: str, joints: np.ndarray, open_rad: float) -> np.ndarray:
    """joints (..., 15) -> the pre-shape (..., 15): each joint the primitive moves goes
    `open_rad` back against its closing direction, but not past the primitive's open
    shape; the joints it holds are at the open shape. open_rad = inf gives the open shape."""
    closing = closing_direction(primitive)
    open_shape = primitive_mapping(primitive).open_joints
    with np.errstate(invalid="ignore"):  # inf * 0 for held joints, replaced below
        opened = joints - open_rad * closing
    return np.where(
        closing > 0,
        np.maximum(opened, open_shape),
        np.where(closing < 0, np.minimum(opened, open_shape), open_shape),
    )


class HandPoints:
    """The hand-surface points the energy reads features at, as a differentiable function
    of the palm pose and the primitive command.

    Every finger is driven by one command of the primitive (or held), so a finger point's
    position in the hand base frame depends on one scalar c in [0, 1]. With
    `fk_table_steps` set, those positions are tabulated by the forward kinematics at
    c = 0, 1/S, ..., 1 once and read by linear interpolation (exact at the grid, a few
    micrometres between; the gradient is the table's slope): a handful of tensor ops per
    iteration instead of the whole FK chain. With None, the FK runs at every call.

    Inside the optimiser the points travel as planes, (B, 3, M): the palm's rigid motion
    is then one (3, 3) @ (3, M) product per grasp, faster on a CPU than (M, 3) @ (3, 3),
    and `weighted_scalars_planes` reads them without a copy (chosen by measurement:
    docs/experiments/2026-12-18-planner-loop-speed.md).
    """

    def __init__(self, config: PlannerConfig, primitive: str):
        self.primitive = primitive
        self.model = hand_model(config.hand_points)
        points_link = self.model.points_link
        link_index = self.model.link_index
        keep = torch.ones(len(link_index), dtype=torch.bool)
        if config.inner_side_only:
            inner_face_x = float(PALM_ORIGIN_BASE_M[0]) - 1e-3
            keep = (link_index != 0) | (points_link[:, 0] >= inner_face_x)
        palm = keep & (link_index == 0)
        finger = keep & (link_index != 0)
        # Which of the hand model's points these are, in the order `world` returns them.
        self.point_ids = torch.cat([torch.nonzero(palm)[:, 0], torch.nonzero(finger)[:, 0]])
        self.palm_points_base = points_link[palm]  # (P, 3), palm link frame = base frame
        self.palm_planes_base = self.palm_points_base.T.contiguous()  # (3, P)
        self.finger_points_link = points_link[finger]  # (F, 3) in their links' frames
        self.finger_link_index = link_index[finger]  # (F,)
        self.steps = config.fk_table_steps
        # The pre-shape `preshape_base_planes` gives, once `set_preshape` chose it: the
        # open shape's points (B = 1), or a table of the opened joints', or neither (FK at
        # every call).
        self.preshape_open_rad: float | None = None
        self.open_planes_base: torch.Tensor | None = None
        self.preshape_table: torch.Tensor | None = None
        # (15,) the closing direction and open shape, for the pre-shape.
        self.closing = torch.as_tensor(closing_direction(primitive), dtype=torch.float32)
        self.open_joints = torch.as_tensor(
            primitive_mapping(primitive).open_joints, dtype=torch.float32
        )
        self.T_palm_base = self.model.T_palm_base
        if self.steps is not None:
            self._build_table(self.steps)

    def to(self, device: torch.device) -> HandPoints:
        """The points and tables moved to `device` for the loop (built on the host). On a
        device other than the CPU the loop reads the FK tables only: `world_fk` and the
        FK-at-every-call path stay on the host."""
        device = torch.device(device)
        if device.type != "cpu" and self.steps is None:
            raise ValueError("the planner runs on a GPU with FK tables only (fk_table_steps)")
        for name in (
            "palm_planes_base",
            "table",
            "column",
            "point_offset",
            "open_planes_base",
            "preshape_table",
            "T_palm_base",
        ):
            value = getattr(self, name, None)
            if value is not None:
                setattr(self, name, value.to(device))
        return self

    def _build_table(self, steps: int) -> None:
        mapping = primitive_mapping(self.primitive)
        grid = torch.linspace(0.0, 1.0, steps + 1)
        self.grid_joints = joints_from_command(  # (S + 1, 15), the joints of c = i / S
            self.primitive, grid[:, None].expand(-1, mapping.command_dim).contiguous()
        )
        self.table = self._tabulate(self.grid_joints)  # ((S + 1) * F, 3) base frame
        # Which command moves each finger point (held fingers: any, their rows are constant).
        finger_of_link = (self.finger_link_index - 1) // len(FINGER_LINK_SUFFIXES)
        column = np.zeros(len(finger_of_link), dtype=np.int64)
        for point, finger in enumerate(finger_of_link.tolist()):
            rows = slice(finger * DOF_PER_FINGER, (finger + 1) * DOF_PER_FINGER)
            driven = np.flatnonzero(np.any(mapping.mapping[rows] != 0.0, axis=0))
            column[point] = int(driven[0]) if len(driven) else 0
        self.column = torch.from_numpy(column)
        self.point_offset = torch.arange(len(column))

    def _tabulate(self, grid_joints: torch.Tensor) -> torch.Tensor:
        """Joints (S + 1, 15) on the command grid -> the table ((S + 1) * F, 3)."""
        with torch.no_grad():
            return self._fingers_fk(grid_joints.float()).reshape(-1, 3)

    def set_preshape(self, open_rad: float) -> None:
        """The pre-shape `preshape_base_planes` gives: `opened_preshape` of the command's
        joints by `open_rad`; inf: the open shape, one constant hand. With an FK table it
        is tabulated as well (each finger's opened joints are again a function of its own
        command alone), so it costs a table read per iteration instead of the FK chain."""
        self.preshape_open_rad = open_rad
        self.open_planes_base = self.preshape_table = None
        if not np.isfinite(open_rad):
            with torch.no_grad():
                open_fingers = self._fingers_fk(self.open_joints[None])
            self.open_planes_base = self.base_planes_of_fingers(open_fingers)
        elif self.steps is not None:
            opened = opened_preshape(self.primitive, self.grid_joints.double().numpy(), open_rad)
            self.preshape_table = self._tabulate(torch.from_numpy(opened))

    def _fingers_fk(self, joints: torch.Tensor) -> torch.Tensor:
        rotation, position = self.model.kinematics.rotations_positions(joints)
        return pose_points(rotation, position, self.finger_points_link, self.finger_link_index)

    def _fingers_table(self, command: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """command (B, k) -> finger points (B, F, 3) base frame, interpolated in `table`."""
        assert self.steps is not None, "no FK table"
        scaled = command.clamp(0.0, 1.0).index_select(1, self.column) * self.steps  # (B, F)
        lower = scaled.detach().floor().clamp(0, self.steps - 1)
        fraction = (scaled - lower)[..., None]
        row = lower.long() * len(self.column) + self.point_offset
        below = table.index_select(0, row.reshape(-1)).reshape(*row.shape, 3)
        above = table.index_select(0, (row + len(self.column)).reshape(-1))
        return below + fraction * (above.reshape(*row.shape, 3) - below)

    def preshape_base_planes(
        self, command: torch.Tensor, joints: torch.Tensor | None
    ) -> torch.Tensor:
        """The hand (B, 3, M) in the base frame at the pre-shape (`set_preshape`) a grasp
        of this command (B, k) starts from; its joints (B, 15) are read only where
        neither the open shape nor a table gives it (None otherwise)."""
        assert self.preshape_open_rad is not None, "set_preshape first"
        if self.open_planes_base is not None:
            return self.open_planes_base.expand(len(command), -1, -1)
        if self.preshape_table is not None:
            return self.base_planes_of_fingers(self._fingers_table(command, self.preshape_table))
        assert joints is not None, "without an FK table the pre-shape is read from the joints"
        closing, open_joints = self.closing.to(joints.dtype), self.open_joints.to(joints.dtype)
        opened = joints - self.preshape_open_rad * closing
        pre = torch.where(
            closing > 0,
            torch.maximum(opened, open_joints),
            torch.where(closing < 0, torch.minimum(opened, open_joints), open_joints),
        )
        return self.base_planes_of_fingers(self._fingers_fk(pre))

    @property
    def num_points(self) -> int:
        return int(len(self.palm_points_base) + len(self.finger_points_link))

    @property
    def needs_joints(self) -> bool:
        """Whether `base_planes` reads the joints (FK at every call) or only the command."""
        return self.steps is None

    def world_fk(self, joints: torch.Tensor, T_world_palm: torch.Tensor) -> torch.Tensor:
        """Any joints (B, 15), T_world_palm (B, 4, 4) -> points_world (B, M, 3) by FK."""
        planes = self.base_planes_of_fingers(self._fingers_fk(joints))
        return self.planes_to_world(planes, T_world_palm).transpose(1, 2).contiguous()

    def world(
        self, command: torch.Tensor, joints: torch.Tensor | None, T_world_palm: torch.Tensor
    ) -> torch.Tensor:
        """command (B, k), its joints (B, 15) (None if not `needs_joints`), T_world_palm
        (B, 4, 4) -> points_world (B, M, 3), palm points first."""
        planes = self.planes_to_world(self.base_planes(command, joints), T_world_palm)
        return planes.transpose(1, 2).contiguous()

    def base_planes(self, command: torch.Tensor, joints: torch.Tensor | None) -> torch.Tensor:
        """command (B, k), its joints (B, 15) or None -> points (B, 3, M) in the hand
        base frame, palm points first."""
        if self.steps is None:
            assert joints is not None, "without an FK table the points are read from the joints"
            return self.base_planes_of_fingers(self._fingers_fk(joints))
        return self.base_planes_of_fingers(self._fingers_table(command, self.table))

    def base_planes_of_fingers(self, fingers_base: torch.Tensor) -> torch.Tensor:
        """Finger points (B, F, 3) base frame -> the hand's points (B, 3, M), palm first."""
        palm = self.palm_planes_base.expand(len(fingers_base), -1, -1)
        return torch.cat([palm, fingers_base.transpose(1, 2)], dim=2)

    def planes_to_world(
        self, planes_base: torch.Tensor, T_world_palm: torch.Tensor
    ) -> torch.Tensor:
        """Points (B, 3, M) in the hand base frame -> (B, 3, M) world."""
        T_world_base = T_world_palm @ self.T_palm_base
        return T_world_base[:, :3, :3] @ planes_base + T_world_base[:, :3, 3:]
