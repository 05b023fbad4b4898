"""The DLR/HIT Hand II parameter table: the one source of every hand number.

Everything else in `lensdff.shared.hand` (the URDF, PyBullet, the PyTorch kinematics, the
surface points, the primitives) is derived from `HAND`; nothing copies a number from here.

Source of the numbers: the public DLR/HIT Hand II facts (docs/method.md, "The hand"). Where the
public facts are silent (finger radius, how the mass splits over the links, the thumb's
mounting rotation, joint speed) the value is chosen here and says so.

Hand base frame (`*_base`, metres): the wrist flange is the origin; +z runs along the
extended fingers; +x is the palm normal, out of the palm's inner face toward the object;
+y points from the little finger toward the index finger and thumb. The four fingers' base
positions lie near x = 0; the thumb's lies 62 mm in front of them, on a mount that sticks
out of the palm's inner face.

Finger frames: every finger is the same serial chain, attached to the palm through a
fixed *mount* rotation (identity for the four fingers; an opposition rotation for the
thumb). In the mount frame the extended finger runs along +z, flexion (j1, j2, j3) rotates
about +y so that positive angles curl the finger toward +x (the palm side), and abduction
(j0) rotates about -x so that a positive angle tilts the finger toward +y (for the four
fingers: toward the thumb side). j0 and j1 axes intersect at the finger's base position.

Joint vector (15 DoF, `JOINT_NAMES`): finger-major, [thumb j0, j1, j2, index j0, j1, j2,
middle ..., ring ..., little ...]. The URDF has 20 revolute joints (`URDF_JOINT_NAMES`):
the same order with each finger's j3 after its j2; j3 copies j2 (1:1 coupling).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from lensdff.shared.messages import NUM_HAND_JOINTS


@dataclass(frozen=True)
class FingerMount:
    """Where one finger's chain attaches to the palm."""

    name: str
    base_position_mm: tuple[float, float, float]  # j0/j1 axes' intersection, hand base frame
    # Fixed rotation of the finger's mount frame in the hand base frame, URDF convention:
    # R = Rz(yaw) @ Ry(pitch) @ Rx(roll), degrees.
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


# The thumb is a standard finger in fixed opposition: R = Rz(165 deg) @ Ry(-60 deg). Its
# extended direction (mount +z) then points out of the palm and up, (0.84, -0.22, 0.50) in
# the base frame, and its flexion direction (mount +x) is up and back toward the fingers,
# (-0.48, 0.13, 0.87): flexing curls the thumb over the palm toward the index and middle
# fingertips. Chosen (by a small search over mount rotations) so that both the pinch and
# the tripod of `primitives.py` close tip to tip with mid-range joint angles, and so that
# the open thumb leaves the space in front of the palm free.
THUMB_MOUNT_RPY_DEG = (0.0, -60.0, 165.0)


@dataclass(frozen=True)
class HandParams:
    """DLR/HIT Hand II dimensions, limits, masses and contact constants."""

    fingers: tuple[FingerMount, ...] = (
        FingerMount("thumb", (62.2, 44.4, 78.7), THUMB_MOUNT_RPY_DEG),
        FingerMount("index", (-2.5, 36.8, 107.8)),
        FingerMount("middle", (-3.7, 10.0, 117.8)),
        FingerMount("ring", (0.0, -16.8, 112.6)),
        FingerMount("little", (1.0, -43.4, 93.6)),
    )
    # Link lengths, joint axis to joint axis (distal: j3 axis to the fingertip).
    proximal_length_m: float = 0.055
    medial_length_m: float = 0.025
    distal_length_m: float = 0.030  # public figure: about 25-35 mm
    # Chosen: 20 mm thick fingers fit the 26.7 mm spacing between neighbouring fingers.
    finger_radius_m: float = 0.010
    # Per finger joint j0 (abduction), j1 (proximal), j2 (medial), j3 (distal).
    joint_lower_deg: tuple[float, float, float, float] = (-15.0, 0.0, 0.0, 0.0)
    joint_upper_deg: tuple[float, float, float, float] = (15.0, 85.0, 65.0, 65.0)
    joint_effort_nm: tuple[float, float, float, float] = (15.0, 1.15, 0.6, 0.35)
    joint_velocity_rad_s: float = 3.0  # chosen; the public facts give no joint speed
    # Mass split of one finger (chosen; the finger's motors sit in its base and proximal
    # links). The palm gets what is left of the 1.5 kg total.
    total_mass_kg: float = 1.5
    finger_link_mass_kg: tuple[float, float, float, float, float] = (0.05, 0.08, 0.04, 0.03, 0.001)
    # Palm plate, an axis-aligned box in the hand base frame (mm). The public palm size is
    # about 125 x 127 x 134 mm overall. The plate is 127 mm wide (y); its inner face sits
    # one finger radius in front of the finger bases so that flexed fingers close in front
    # of it; it is 65 mm thick; its top stays below the lowest finger base, and knuckle
    # posts fill the gap up to each base. With the thumb mount, the palm link spans
    # 112 x 127 x 118 mm (x, y, z), a little inside the public overall size (whose axes the
    # public facts do not name); the finger base positions, which fix the kinematics, are
    # exact.
    palm_min_mm: tuple[float, float, float] = (-50.0, -63.5, 0.0)
    palm_max_mm: tuple[float, float, float] = (15.0, 63.5, 90.0)
    # The thumb mount: a bar from the palm's inner face out to the thumb's base position,
    # this thick (y and z, mm).
    thumb_mount_thickness_mm: float = 24.0
    lateral_friction: float = 0.8

    @property
    def finger_names(self) -> tuple[str, ...]:
        return tuple(finger.name for finger in self.fingers)

    @property
    def finger_mass_kg(self) -> float:
        return float(sum(self.finger_link_mass_kg))

    @property
    def palm_mass_kg(self) -> float:
        return self.total_mass_kg - len(self.fingers) * self.finger_mass_kg


HAND = HandParams()

FINGER_NAMES: tuple[str, ...] = HAND.finger_names
NUM_FINGERS = len(FINGER_NAMES)
DOF_PER_FINGER = 3  # j0, j1, j2 (j3 is coupled to j2)
URDF_JOINTS_PER_FINGER = 4  # j0, j1, j2, j3
# Links of one finger, base to tip; `tip` is a massless frame at the fingertip.
FINGER_LINK_SUFFIXES: tuple[str, ...] = ("base", "proximal", "medial", "distal", "tip")

JOINT_NAMES: tuple[str, ...] = tuple(
    f"{finger}_j{k}" for finger in FINGER_NAMES for k in range(DOF_PER_FINGER)
)
URDF_JOINT_NAMES: tuple[str, ...] = tuple(
    f"{finger}_j{k}" for finger in FINGER_NAMES for k in range(URDF_JOINTS_PER_FINGER)
)
LINK_NAMES: tuple[str, ...] = ("palm",) + tuple(
    f"{finger}_{suffix}" for finger in FINGER_NAMES for suffix in FINGER_LINK_SUFFIXES
)
FINGERTIP_LINKS: tuple[str, ...] = tuple(f"{finger}_tip" for finger in FINGER_NAMES)
FINGERTIP_LINK_INDEX: tuple[int, ...] = tuple(LINK_NAMES.index(n) for n in FINGERTIP_LINKS)

if len(JOINT_NAMES) != NUM_HAND_JOINTS:
    raise RuntimeError(
        f"the hand table gives {len(JOINT_NAMES)} DoF but messages.NUM_HAND_JOINTS is "
        f"{NUM_HAND_JOINTS}; the two must agree"
    )

# For each of the 20 URDF joints, the index of the DoF (0..14) that drives it: j3 reads j2.
EXPAND_INDEX: np.ndarray = np.array(
    [
        f * DOF_PER_FINGER + min(k, DOF_PER_FINGER - 1)
        for f in range(NUM_FINGERS)
        for k in range(URDF_JOINTS_PER_FINGER)
    ],
    dtype=np.int64,
)
# The same coupling as a matrix: joints_20 = EXPANSION_20_15 @ joints_15.
EXPANSION_20_15: np.ndarray = np.eye(NUM_HAND_JOINTS)[EXPAND_INDEX]

URDF_JOINT_LOWER_RAD: np.ndarray = np.deg2rad(np.tile(HAND.joint_lower_deg, NUM_FINGERS))
URDF_JOINT_UPPER_RAD: np.ndarray = np.deg2rad(np.tile(HAND.joint_upper_deg, NUM_FINGERS))
URDF_JOINT_EFFORT_NM: np.ndarray = np.tile(np.asarray(HAND.joint_effort_nm), NUM_FINGERS)
# For each of the 15 DoF, its slot among the 20 URDF joints (the inverse of EXPAND_INDEX
# where that is one-to-one): joints_15 = joints_20[DOF_URDF_SLOT].
DOF_URDF_SLOT: np.ndarray = np.array(
    [f * URDF_JOINTS_PER_FINGER + k for f in range(NUM_FINGERS) for k in range(DOF_PER_FINGER)],
    dtype=np.int64,
)
JOINT_LOWER_RAD: np.ndarray = URDF_JOINT_LOWER_RAD[DOF_URDF_SLOT]  # (15,)
JOINT_UPPER_RAD: np.ndarray = URDF_JOINT_UPPER_RAD[DOF_URDF_SLOT]  # (15,)
JOINT_EFFORT_NM: np.ndarray = URDF_JOINT_EFFORT_NM[DOF_URDF_SLOT]  # (15,)
for _array in (
    EXPAND_INDEX,
    DOF_URDF_SLOT,
    EXPANSION_20_15,
    URDF_JOINT_LOWER_RAD,
    URDF_JOINT_UPPER_RAD,
    URDF_JOINT_EFFORT_NM,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    JOINT_EFFORT_NM,
):
    _array.setflags(write=False)  # shared constants: a caller must not edit them in place


_EXPAND_INDEX_TORCH = torch.from_numpy(EXPAND_INDEX.copy())


def expand_joints(joints: np.ndarray) -> np.ndarray:
    """(..., 15) DoF -> (..., 20) URDF joint values, each finger's j3 set equal to its j2.

    PyBullet and pytorch-kinematics both ignore `<mimic>`, so every consumer of the URDF
    goes through this function (or `expand_joints_torch`) to apply the 1:1 coupling.
    """
    joints = np.asarray(joints)
    if joints.shape[-1] != NUM_HAND_JOINTS:
        raise ValueError(f"joints must end in {NUM_HAND_JOINTS} values, got {joints.shape}")
    return joints[..., EXPAND_INDEX]


def expand_joints_torch(joints: torch.Tensor) -> torch.Tensor:
    """(..., 15) -> (..., 20) like `expand_joints`, differentiable (the gradient of j3 flows
    into j2)."""
    if joints.shape[-1] != NUM_HAND_JOINTS:
        raise ValueError(f"joints must end in {NUM_HAND_JOINTS} values, got {tuple(joints.shape)}")
    return joints.index_select(-1, _EXPAND_INDEX_TORCH.to(joints.device))


def clamp_to_limits(joints: np.ndarray) -> np.ndarray:
    """(..., 15) joints clipped into the hand's joint limits."""
    return np.clip(joints, JOINT_LOWER_RAD, JOINT_UPPER_RAD)


def within_limits(joints: np.ndarray, tolerance_rad: float = 1e-9) -> bool:
    """Whether every value of a (..., 15) joint array lies inside the hand's limits."""
    joints = np.asarray(joints)
    return bool(
        np.all(joints >= JOINT_LOWER_RAD - tolerance_rad)
        and np.all(joints <= JOINT_UPPER_RAD + tolerance_rad)
    )
