"""The DLR/HIT Hand II model: parameter table, URDF, kinematics, surface points, grasps.

Conventions (details in the module docstrings):

- Hand base frame (`*_base`): origin at the wrist flange, +z along the extended fingers,
  +x the palm normal out of the palm's inner face (toward the object), +y from the little
  finger toward the index finger and thumb (`params.py`).
- Palm grasp frame (`*_palm`): origin at the centre of the palm's inner face, axes parallel
  to the base frame's (x toward the object, y little -> index/thumb, z along the fingers).
  Grasps are `T_world_palm`; `T_BASE_PALM` is a pure translation (`structure.py`).
- Joints: 15 DoF in `JOINT_NAMES` order, finger-major [thumb j0, j1, j2, index ..., middle
  ..., ring ..., little ...], radians; the URDF's 20 joints add each finger's j3 = j2
  (`expand_joints`). j0 abduction, j1 proximal flexion, j2 medial flexion.
- Grasp vector: 24 values [joints (15), t_world_palm (3), first two columns of R (6)]
  (`grasp.py`).
- Primitives: joints = clamp(offset + M c, lower, upper), c in [0, 1]^k (`primitives.py`).

Modules: `params` (the table), `structure` (tree, shapes, palm frame), `urdf`,
`kinematics` (PyTorch FK), `surface` (surface points), `model` (FK + points),
`grasp` (24-D vector), `primitives`, `pybullet_hand` (simulator helpers),
`render_primitives` (the documentation pictures).
"""

from lensdff.shared.hand.grasp import (
    GRASP_DIM,
    grasp_from_pose,
    grasp_from_pose_np,
    matrix_from_rotation_6d,
    matrix_from_rotation_6d_np,
    pack_grasp,
    pack_grasp_np,
    pose_from_grasp,
    pose_from_grasp_np,
    rotation_6d_from_matrix,
    rotation_6d_from_matrix_np,
    unpack_grasp,
    unpack_grasp_np,
)
from lensdff.shared.hand.kinematics import HandKinematics, forward_kinematics, link_poses_world
from lensdff.shared.hand.model import HandModel, hand_model, hand_points_world
from lensdff.shared.hand.params import (
    FINGER_NAMES,
    HAND,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_UPPER_RAD,
    LINK_NAMES,
    URDF_JOINT_NAMES,
    expand_joints,
    expand_joints_torch,
)
from lensdff.shared.hand.primitives import (
    PRIMITIVE_TABLE,
    closed_joints,
    command_dim,
    command_from_joints_np,
    joints_from_command,
    joints_from_command_np,
    open_joints,
    primitive_mapping,
)
from lensdff.shared.hand.structure import T_BASE_PALM, T_PALM_BASE
from lensdff.shared.hand.surface import sample_surface_points
from lensdff.shared.hand.urdf import hand_urdf

__all__ = [
    "FINGER_NAMES",
    "GRASP_DIM",
    "HAND",
    "JOINT_LOWER_RAD",
    "JOINT_NAMES",
    "JOINT_UPPER_RAD",
    "LINK_NAMES",
    "PRIMITIVE_TABLE",
    "T_BASE_PALM",
    "T_PALM_BASE",
    "URDF_JOINT_NAMES",
    "HandKinematics",
    "HandModel",
    "closed_joints",
    "command_dim",
    "command_from_joints_np",
    "expand_joints",
    "expand_joints_torch",
    "forward_kinematics",
    "grasp_from_pose",
    "grasp_from_pose_np",
    "hand_model",
    "hand_points_world",
    "hand_urdf",
    "joints_from_command",
    "joints_from_command_np",
    "link_poses_world",
    "matrix_from_rotation_6d",
    "matrix_from_rotation_6d_np",
    "open_joints",
    "pack_grasp",
    "pack_grasp_np",
    "pose_from_grasp",
    "pose_from_grasp_np",
    "primitive_mapping",
    "rotation_6d_from_matrix",
    "rotation_6d_from_matrix_np",
    "sample_surface_points",
    "unpack_grasp",
    "unpack_grasp_np",
]
