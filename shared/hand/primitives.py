"""The five grasp primitives as eigengrasp mappings (paper Sec. III-D, after Ciocarlie 2009).

Each primitive maps a low-dimensional command c in [0, 1]^k to the 15 joints:

    joints = clamp(offset + M c, lower, upper)          M: (15, k), offset: (15,)

c = 0 is the primitive's open pre-shape (`offset`), c = 1 its closed shape. Fingers that
move together share one command (their rows of M are non-zero in the same column: the
paper's "identical joint commands"); fingers the primitive does not use are held at a fixed
pose (zero rows of M). Every joint is driven by at most one command, so the box
[lower, upper] (the primitive's allowed joint range, within the hand's limits) is exactly
the range that c in [0, 1]^k sweeps: the optimiser works on c (the paper's reduced grasp
g_p), and joints outside the primitive's range are clamped back into it.

`PRIMITIVE_TABLE` is the one data table; `lensdff.shared.messages.PRIMITIVES` names the
primitives. Angles in the table are degrees, (j0 abduction, j1 proximal, j2 medial = distal)
per finger; j0 > 0 tilts a finger toward +y of its mount (for the thumb: across the palm,
toward the little finger), j1, j2 > 0 curl it (see `params.py`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from lensdff.shared.hand.params import (
    DOF_PER_FINGER,
    FINGER_NAMES,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    NUM_HAND_JOINTS,
)
from lensdff.shared.messages import PRIMITIVES

Degrees3 = tuple[float, float, float]


@dataclass(frozen=True)
class FingerMotion:
    """How one finger moves in a primitive: from `open_deg` at c = 0 to `closed_deg` at
    c = 1, driven by command `command`, or held at `open_deg` when `command` is None."""

    open_deg: Degrees3
    closed_deg: Degrees3 | None = None
    command: int | None = None

    @staticmethod
    def held(pose_deg: Degrees3) -> FingerMotion:
        return FingerMotion(open_deg=pose_deg)


@dataclass(frozen=True)
class PrimitiveSpec:
    """One row of the primitive table."""

    description: str
    commands: tuple[str, ...]  # what each of the k commands does
    fingers: dict[str, FingerMotion]  # every finger in FINGER_NAMES


_STRAIGHT: Degrees3 = (0.0, 0.0, 0.0)
# Fingers a primitive does not use are curled out of the way of the object.
_CURLED_AWAY: Degrees3 = (0.0, 75.0, 60.0)

PRIMITIVE_TABLE: dict[str, PrimitiveSpec] = {
    "hook": PrimitiveSpec(
        description=(
            "The four fingers bend at j1 and j2 together into a hook (for handles, bags); "
            "the thumb stays extended and abducted away from the palm."
        ),
        commands=("four fingers hook",),
        fingers={
            "thumb": FingerMotion.held((-15.0, 0.0, 0.0)),
            **{
                name: FingerMotion(_STRAIGHT, (0.0, 40.0, 65.0), command=0)
                for name in ("index", "middle", "ring", "little")
            },
        },
    ),
    "cylindrical": PrimitiveSpec(
        description=(
            "A power wrap: the four fingers curl together (command 0) and the thumb opposes "
            "them from the other side (command 1)."
        ),
        commands=("four fingers curl", "thumb curls"),
        fingers={
            "thumb": FingerMotion((5.0, 0.0, 0.0), (5.0, 60.0, 50.0), command=1),
            **{
                name: FingerMotion(_STRAIGHT, (0.0, 80.0, 60.0), command=0)
                for name in ("index", "middle", "ring", "little")
            },
        },
    ),
    "pinch": PrimitiveSpec(
        description=(
            "A precision pinch: only the thumb and the index finger move, on one shared "
            "command, until their tips meet; the other three fingers are curled away."
        ),
        commands=("thumb and index close",),
        fingers={
            "thumb": FingerMotion((4.0, 0.0, 0.0), (4.0, 19.0, 42.0), command=0),
            "index": FingerMotion(_STRAIGHT, (0.0, 30.0, 30.0), command=0),
            "middle": FingerMotion.held(_CURLED_AWAY),
            "ring": FingerMotion.held(_CURLED_AWAY),
            "little": FingerMotion.held(_CURLED_AWAY),
        },
    ),
    "tripod": PrimitiveSpec(
        description=(
            "A tripod: thumb, index and middle close on one shared command until the thumb "
            "tip meets the index and middle tips; ring and little are curled away."
        ),
        commands=("thumb, index and middle close",),
        fingers={
            "thumb": FingerMotion((12.0, 0.0, 0.0), (12.0, 4.0, 47.0), command=0),
            "index": FingerMotion(_STRAIGHT, (0.0, 40.0, 29.0), command=0),
            "middle": FingerMotion(_STRAIGHT, (0.0, 45.0, 28.0), command=0),
            "ring": FingerMotion.held(_CURLED_AWAY),
            "little": FingerMotion.held(_CURLED_AWAY),
        },
    ),
    "lumbrical": PrimitiveSpec(
        description=(
            "A lumbrical (flat) grasp: the four fingers bend only at j1 with j2 = j3 = 0, "
            "flat against one face of a box (command 0); the thumb presses the opposite "
            "face from below (command 1); its pad already faces the fingers, so it moves "
            "little."
        ),
        commands=("four fingers bend at j1", "thumb closes"),
        fingers={
            "thumb": FingerMotion((10.0, 0.0, 0.0), (10.0, 15.0, 5.0), command=1),
            **{
                name: FingerMotion(_STRAIGHT, (0.0, 80.0, 0.0), command=0)
                for name in ("index", "middle", "ring", "little")
            },
        },
    ),
}


@dataclass(frozen=True)
class PrimitiveMapping:
    """A primitive as arrays: joints = clamp(offset + mapping @ c, lower, upper)."""

    name: str
    command_names: tuple[str, ...]
    mapping: np.ndarray  # M (15, k) rad per unit command
    offset: np.ndarray  # (15,) rad, the open pre-shape (c = 0)
    lower: np.ndarray  # (15,) rad, the primitive's allowed range
    upper: np.ndarray  # (15,) rad
    active: np.ndarray  # (15,) bool, joints some command moves

    @property
    def command_dim(self) -> int:
        return int(self.mapping.shape[1])

    @property
    def open_joints(self) -> np.ndarray:
        return self.offset.copy()

    @property
    def closed_joints(self) -> np.ndarray:
        return self.offset + self.mapping.sum(axis=1)


def _build(name: str, spec: PrimitiveSpec) -> PrimitiveMapping:
    if set(spec.fingers) != set(FINGER_NAMES):
        raise ValueError(f"primitive {name!r} must list every finger {FINGER_NAMES}")
    k = len(spec.commands)
    mapping = np.zeros((NUM_HAND_JOINTS, k))
    offset = np.zeros(NUM_HAND_JOINTS)
    for f, finger in enumerate(FINGER_NAMES):
        motion = spec.fingers[finger]
        rows = slice(f * DOF_PER_FINGER, (f + 1) * DOF_PER_FINGER)
        offset[rows] = np.deg2rad(motion.open_deg)
        if motion.command is not None:
            if motion.closed_deg is None or not 0 <= motion.command < k:
                raise ValueError(f"primitive {name!r}, {finger}: bad command or closed pose")
            mapping[rows, motion.command] = np.deg2rad(motion.closed_deg) - offset[rows]
    closed = offset + mapping.sum(axis=1)
    lower, upper = np.minimum(offset, closed), np.maximum(offset, closed)
    if np.any(lower < JOINT_LOWER_RAD - 1e-12) or np.any(upper > JOINT_UPPER_RAD + 1e-12):
        raise ValueError(f"primitive {name!r} leaves the hand's joint limits")
    if np.any(np.count_nonzero(mapping, axis=1) > 1):
        raise ValueError(f"primitive {name!r}: a joint is driven by more than one command")
    arrays = dict(mapping=mapping, offset=offset, lower=lower, upper=upper)
    for array in arrays.values():
        array.setflags(write=False)
    active = np.count_nonzero(mapping, axis=1) > 0
    active.setflags(write=False)
    return PrimitiveMapping(name=name, command_names=spec.commands, active=active, **arrays)


if set(PRIMITIVE_TABLE) != set(PRIMITIVES):
    raise RuntimeError(f"PRIMITIVE_TABLE covers {sorted(PRIMITIVE_TABLE)}, not {PRIMITIVES}")
MAPPINGS: dict[str, PrimitiveMapping] = {
    name: _build(name, PRIMITIVE_TABLE[name]) for name in PRIMITIVES
}


def primitive_mapping(primitive: str) -> PrimitiveMapping:
    """The arrays of one primitive; ValueError naming the valid ones for an unknown name."""
    try:
        return MAPPINGS[primitive]
    except KeyError:
        raise ValueError(
            f"unknown grasp primitive {primitive!r}; choose one of {', '.join(PRIMITIVES)}"
        ) from None


def command_dim(primitive: str) -> int:
    """k, the number of commands of a primitive."""
    return primitive_mapping(primitive).command_dim


def open_joints(primitive: str) -> np.ndarray:
    """(15,) rad, the pre-shape (c = 0)."""
    return primitive_mapping(primitive).open_joints


def closed_joints(primitive: str) -> np.ndarray:
    """(15,) rad, the closed shape (c = 1)."""
    return primitive_mapping(primitive).closed_joints


def joints_from_command_np(primitive: str, command: np.ndarray) -> np.ndarray:
    """command (..., k) -> joints (..., 15) rad, clamped into the primitive's range."""
    mapping = primitive_mapping(primitive)
    command = np.asarray(command, dtype=float)
    _check_command(mapping, command.shape)
    joints = mapping.offset + command @ mapping.mapping.T
    return np.clip(joints, mapping.lower, mapping.upper)


def command_from_joints_np(primitive: str, joints: np.ndarray) -> np.ndarray:
    """joints (..., 15) -> the command (..., k) in [0, 1] whose joints are closest (least
    squares over the active joints): the paper's reduced grasp g_p of a full grasp."""
    mapping = primitive_mapping(primitive)
    joints = np.asarray(joints, dtype=float)
    command = (joints - mapping.offset) @ np.linalg.pinv(mapping.mapping).T
    return np.clip(command, 0.0, 1.0)


@functools.lru_cache(maxsize=64)
def _tensors(
    primitive: str, dtype: torch.dtype, device: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    mapping = primitive_mapping(primitive)
    return tuple(  # type: ignore[return-value]
        torch.tensor(array, dtype=dtype, device=device)
        for array in (mapping.mapping, mapping.offset, mapping.lower, mapping.upper)
    )


def joints_from_command(primitive: str, command: torch.Tensor) -> torch.Tensor:
    """command (B, k) -> joints (B, 15) rad, differentiable, clamped into the primitive's
    range (the gradient is zero for a joint pushed past its end of the range)."""
    mapping = primitive_mapping(primitive)
    _check_command(mapping, tuple(command.shape))
    matrix, offset, lower, upper = _tensors(primitive, command.dtype, str(command.device))
    joints = offset + command @ matrix.T
    return torch.clamp(joints, lower, upper)


def _check_command(mapping: PrimitiveMapping, shape: tuple[int, ...]) -> None:
    if len(shape) == 0 or shape[-1] != mapping.command_dim:
        raise ValueError(
            f"primitive {mapping.name!r} takes {mapping.command_dim} command value(s) per "
            f"grasp, got shape {tuple(shape)}"
        )
