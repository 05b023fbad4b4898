"""The hand's kinematic tree, link geometry, masses and palm grasp frame, built from `HAND`.

This is the one description that the URDF writer (`urdf.py`), the PyTorch kinematics
(`kinematics.py`) and the surface sampler (`surface.py`) all read, so the three can never
disagree about where a joint or a collision shape is.

Per finger (names `<finger>_<suffix>`), base to tip:

    palm --j0 (abduction, about -x)--> base --j1 (flexion, +y)--> proximal
         --j2 (+y, 55 mm up)--> medial --j3 (+y, 25 mm up, = j2)--> distal
         --tip (fixed, 30 mm up)--> tip

Palm grasp frame (`*_palm`, the frame grasps are expressed in, `T_world_palm`): origin at
the centre of the palm plate's inner face; x along the palm normal toward the object (+x of
the hand base frame); y from the little finger side toward the thumb/index side (+y of the
base frame); z = x cross y, along the extended fingers (+z of the base frame). So
`T_BASE_PALM` is a pure translation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from lensdff.shared.hand.params import (
    DOF_PER_FINGER,
    FINGER_LINK_SUFFIXES,
    HAND,
    LINK_NAMES,
    URDF_JOINT_EFFORT_NM,
    URDF_JOINT_LOWER_RAD,
    URDF_JOINT_NAMES,
    URDF_JOINT_UPPER_RAD,
    URDF_JOINTS_PER_FINGER,
)
from lensdff.shared.hand.shapes import Box, Capsule, Cylinder, Shape, solid_inertia

MM = 1e-3

ABDUCTION_AXIS = (-1.0, 0.0, 0.0)  # positive j0 tilts a finger toward +y of its mount
FLEXION_AXIS = (0.0, 1.0, 0.0)  # positive j1..j3 curl a finger toward +x of its mount


@dataclass(frozen=True)
class LinkSpec:
    name: str
    mass_kg: float
    com_m: tuple[float, float, float]  # centre of mass in the link frame
    inertia_kgm2: tuple[float, float, float]  # principal moments about the CoM (axes = link)
    shapes: tuple[Shape, ...]  # collision (and visual) geometry in the link frame


@dataclass(frozen=True)
class JointSpec:
    name: str
    kind: str  # "revolute" or "fixed"
    parent: str
    child: str
    origin_xyz_m: tuple[float, float, float]  # child frame in the parent frame at angle 0
    origin_rpy_rad: tuple[float, float, float]  # URDF: R = Rz(yaw) Ry(pitch) Rx(roll)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    urdf_index: int | None = None  # slot in the 20 URDF joint values (None: fixed)
    lower_rad: float = 0.0
    upper_rad: float = 0.0
    effort_nm: float = 0.0
    mimic: str | None = None  # the joint this one copies 1:1 (j3 -> j2)


def rpy_to_matrix(rpy_rad: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) -> (3, 3) rotation Rz(y) @ Ry(p) @ Rx(r)."""
    roll, pitch, yaw = (float(v) for v in rpy_rad)
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def _palm_shapes() -> tuple[Shape, ...]:
    lo = np.asarray(HAND.palm_min_mm) * MM
    hi = np.asarray(HAND.palm_max_mm) * MM
    shapes: list[Shape] = [Box(tuple((lo + hi) / 2.0), tuple(hi - lo))]
    radius = HAND.finger_radius_m
    for finger in HAND.fingers[1:]:
        base = np.asarray(finger.base_position_mm) * MM
        # A knuckle post from the plate's top up to the finger's base, so that no finger
        # floats above the palm.
        height = base[2] - hi[2]
        if height > 1e-6:
            center = (base[0], base[1], hi[2] + height / 2.0)
            shapes.append(Cylinder(center, radius, float(height)))
    thumb = np.asarray(HAND.fingers[0].base_position_mm) * MM
    thickness = HAND.thumb_mount_thickness_mm * MM
    reach = thumb[0] - hi[0]
    shapes.append(
        Box((hi[0] + reach / 2.0, thumb[1], thumb[2]), (float(reach), thickness, thickness))
    )
    return tuple(shapes)


def _palm_link() -> LinkSpec:
    plate = _palm_shapes()[0]
    assert isinstance(plate, Box)
    return LinkSpec(
        "palm",
        HAND.palm_mass_kg,
        plate.center_m,
        solid_inertia(plate, HAND.palm_mass_kg),
        _palm_shapes(),
    )


def _finger_links(finger: str) -> list[LinkSpec]:
    r = HAND.finger_radius_m
    m_base, m_proximal, m_medial, m_distal, m_tip = HAND.finger_link_mass_kg
    proximal = Capsule((0.0, 0.0, HAND.proximal_length_m / 2.0), r, HAND.proximal_length_m)
    medial = Capsule((0.0, 0.0, HAND.medial_length_m / 2.0), r, HAND.medial_length_m)
    # The distal capsule's far cap ends exactly at the fingertip.
    distal_cylinder = HAND.distal_length_m - r
    distal = Capsule((0.0, 0.0, distal_cylinder / 2.0), r, distal_cylinder)
    ball = 0.4 * r * r  # solid-sphere moment per kg for the shapeless base and tip links
    links = [
        LinkSpec(f"{finger}_base", m_base, (0.0, 0.0, 0.0), (ball * m_base,) * 3, ()),
        LinkSpec(
            f"{finger}_proximal",
            m_proximal,
            proximal.center_m,
            solid_inertia(proximal, m_proximal),
            (proximal,),
        ),
        LinkSpec(
            f"{finger}_medial",
            m_medial,
            medial.center_m,
            solid_inertia(medial, m_medial),
            (medial,),
        ),
        LinkSpec(
            f"{finger}_distal",
            m_distal,
            distal.center_m,
            solid_inertia(distal, m_distal),
            (distal,),
        ),
        LinkSpec(f"{finger}_tip", m_tip, (0.0, 0.0, 0.0), (ball * m_tip,) * 3, ()),
    ]
    assert [link.name for link in links] == [f"{finger}_{s}" for s in FINGER_LINK_SUFFIXES]
    return links


def _finger_joints(finger_index: int) -> list[JointSpec]:
    mount = HAND.fingers[finger_index]
    name = mount.name
    first = finger_index * URDF_JOINTS_PER_FINGER

    def revolute(k: int, parent: str, child: str, xyz: tuple[float, float, float]) -> JointSpec:
        slot = first + k
        return JointSpec(
            name=URDF_JOINT_NAMES[slot],
            kind="revolute",
            parent=parent,
            child=child,
            origin_xyz_m=xyz,
            origin_rpy_rad=(0.0, 0.0, 0.0),
            axis=ABDUCTION_AXIS if k == 0 else FLEXION_AXIS,
            urdf_index=slot,
            lower_rad=float(URDF_JOINT_LOWER_RAD[slot]),
            upper_rad=float(URDF_JOINT_UPPER_RAD[slot]),
            effort_nm=float(URDF_JOINT_EFFORT_NM[slot]),
            mimic=URDF_JOINT_NAMES[first + DOF_PER_FINGER - 1] if k == 3 else None,
        )

    x_mm, y_mm, z_mm = mount.base_position_mm
    roll, pitch, yaw = (float(v) for v in np.deg2rad(mount.mount_rpy_deg))
    j0 = replace(
        revolute(0, "palm", f"{name}_base", (x_mm * MM, y_mm * MM, z_mm * MM)),
        origin_rpy_rad=(roll, pitch, yaw),
    )
    return [
        j0,
        revolute(1, f"{name}_base", f"{name}_proximal", (0.0, 0.0, 0.0)),
        revolute(2, f"{name}_proximal", f"{name}_medial", (0.0, 0.0, HAND.proximal_length_m)),
        revolute(3, f"{name}_medial", f"{name}_distal", (0.0, 0.0, HAND.medial_length_m)),
        JointSpec(
            name=f"{name}_tip_joint",
            kind="fixed",
            parent=f"{name}_distal",
            child=f"{name}_tip",
            origin_xyz_m=(0.0, 0.0, HAND.distal_length_m),
            origin_rpy_rad=(0.0, 0.0, 0.0),
        ),
    ]


LINKS: tuple[LinkSpec, ...] = (_palm_link(),) + tuple(
    link for finger in HAND.finger_names for link in _finger_links(finger)
)
JOINTS: tuple[JointSpec, ...] = tuple(
    joint for f in range(len(HAND.fingers)) for joint in _finger_joints(f)
)
if tuple(link.name for link in LINKS) != LINK_NAMES:
    raise RuntimeError("structure.LINKS is out of step with params.LINK_NAMES")
if tuple(j.name for j in JOINTS if j.kind == "revolute") != URDF_JOINT_NAMES:
    raise RuntimeError("structure.JOINTS is out of step with params.URDF_JOINT_NAMES")

LINK_INDEX: dict[str, int] = {name: i for i, name in enumerate(LINK_NAMES)}
PALM_SHAPES: tuple[Shape, ...] = LINKS[0].shapes
_PLATE = PALM_SHAPES[0]
assert isinstance(_PLATE, Box)

# Palm grasp frame in the hand base frame (see the module docstring): a pure translation to
# the centre of the plate's inner face.
PALM_ORIGIN_BASE_M: np.ndarray = np.array(
    [_PLATE.center_m[0] + _PLATE.size_m[0] / 2.0, _PLATE.center_m[1], _PLATE.center_m[2]]
)
T_BASE_PALM: np.ndarray = np.eye(4)
T_BASE_PALM[:3, 3] = PALM_ORIGIN_BASE_M
T_PALM_BASE: np.ndarray = np.linalg.inv(T_BASE_PALM)
for _array in (PALM_ORIGIN_BASE_M, T_BASE_PALM, T_PALM_BASE):
    _array.setflags(write=False)


def link_origin_transform(joint: JointSpec) -> np.ndarray:
    """(4, 4) pose of a joint's child frame in its parent frame at joint angle zero."""
    transform = np.eye(4)
    transform[:3, :3] = rpy_to_matrix(joint.origin_rpy_rad)
    transform[:3, 3] = joint.origin_xyz_m
    return transform


def T_world_base_from_palm(T_world_palm: np.ndarray) -> np.ndarray:
    """(..., 4, 4) palm grasp frame in world -> hand base frame in world."""
    return np.asarray(T_world_palm) @ T_PALM_BASE


def T_world_palm_from_base(T_world_base: np.ndarray) -> np.ndarray:
    """(..., 4, 4) hand base frame in world -> palm grasp frame in world."""
    return np.asarray(T_world_base) @ T_BASE_PALM
