"""Grasp primitives: eigengrasp shapes, ranges, held fingers, and that closing closes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lensdff.shared.hand import primitives
from lensdff.shared.hand.kinematics import forward_kinematics
from lensdff.shared.hand.params import (
    FINGER_NAMES,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    within_limits,
)
from lensdff.shared.hand.primitives import (
    MAPPINGS,
    closed_joints,
    command_dim,
    command_from_joints_np,
    joints_from_command,
    joints_from_command_np,
    open_joints,
    primitive_mapping,
)
from lensdff.shared.hand.structure import LINK_INDEX, PALM_ORIGIN_BASE_M
from lensdff.shared.messages import PRIMITIVES

EXPECTED_DIM = {"hook": 1, "cylindrical": 2, "pinch": 1, "tripod": 1, "lumbrical": 2}


def finger_rows(finger: str) -> slice:
    f = FINGER_NAMES.index(finger)
    return slice(3 * f, 3 * f + 3)


def tips_m(joints: np.ndarray) -> dict[str, np.ndarray]:
    poses = forward_kinematics(torch.from_numpy(np.asarray(joints, float))[None])[0].numpy()
    return {f: poses[LINK_INDEX[f"{f}_tip"], :3, 3] for f in FINGER_NAMES}


def test_the_table_covers_exactly_the_message_primitives():
    assert set(primitives.PRIMITIVE_TABLE) == set(PRIMITIVES) == set(MAPPINGS)
    with pytest.raises(ValueError, match="hook"):
        primitive_mapping("power")


@pytest.mark.parametrize("name", PRIMITIVES)
def test_shapes_range_and_endpoints(name):
    mapping = primitive_mapping(name)
    k = command_dim(name)
    assert k == EXPECTED_DIM[name] == len(mapping.command_names)
    assert mapping.mapping.shape == (15, k) and mapping.offset.shape == (15,)
    np.testing.assert_allclose(joints_from_command_np(name, np.zeros(k)), open_joints(name))
    np.testing.assert_allclose(joints_from_command_np(name, np.ones(k)), closed_joints(name))
    assert within_limits(open_joints(name)) and within_limits(closed_joints(name))
    assert np.all(mapping.lower >= JOINT_LOWER_RAD) and np.all(mapping.upper <= JOINT_UPPER_RAD)
    # The pre-shape is open: no joint flexes more than when closed.
    flexion = np.ones(15, dtype=bool)
    flexion[::3] = False  # j0 (abduction) is not flexion
    assert np.all(open_joints(name)[flexion] <= closed_joints(name)[flexion])
    assert np.sum(closed_joints(name)[flexion] - open_joints(name)[flexion]) > np.deg2rad(50)


@pytest.mark.parametrize("name", PRIMITIVES)
def test_commands_stay_in_range_and_inactive_fingers_are_held(name):
    mapping = primitive_mapping(name)
    rng = np.random.default_rng(0)
    commands = rng.uniform(-0.5, 1.5, size=(200, mapping.command_dim))  # also past the ends
    joints = joints_from_command_np(name, commands)
    assert joints.shape == (200, 15)
    assert np.all(joints >= mapping.lower - 1e-12) and np.all(joints <= mapping.upper + 1e-12)
    assert within_limits(joints)
    held = ~mapping.active
    np.testing.assert_allclose(
        joints[:, held], np.broadcast_to(mapping.offset[held], (200, held.sum()))
    )
    # Each finger moves with exactly one command (coupled fingers share it).
    for finger in FINGER_NAMES:
        columns = np.flatnonzero(np.abs(mapping.mapping[finger_rows(finger)]).sum(axis=0))
        assert len(columns) <= 1


def test_pinch_moves_only_thumb_and_index_on_one_command():
    mapping = primitive_mapping("pinch")
    assert mapping.command_dim == 1
    moving = {f for f in FINGER_NAMES if mapping.active[finger_rows(f)].any()}
    assert moving == {"thumb", "index"}
    half = joints_from_command_np("pinch", [0.5])
    for finger in ("middle", "ring", "little"):
        np.testing.assert_allclose(
            half[finger_rows(finger)], open_joints("pinch")[finger_rows(finger)]
        )


def test_tripod_moves_thumb_index_middle_and_hook_leaves_the_thumb():
    tripod = primitive_mapping("tripod")
    assert {f for f in FINGER_NAMES if tripod.active[finger_rows(f)].any()} == {
        "thumb",
        "index",
        "middle",
    }
    hook = primitive_mapping("hook")
    assert not hook.active[finger_rows("thumb")].any()
    lumbrical = primitive_mapping("lumbrical")
    for finger in ("index", "middle", "ring", "little"):
        j0, j1, j2 = closed_joints("lumbrical")[finger_rows(finger)]
        assert j2 == 0.0 and j1 > np.deg2rad(60)  # flat fingers bent at the MCP only
        assert lumbrical.active[finger_rows(finger)][1]


def test_closing_a_pinch_brings_thumb_and_index_tips_together():
    open_gap = np.linalg.norm(
        np.subtract(*[tips_m(open_joints("pinch"))[f] for f in ("thumb", "index")])
    )
    closed = tips_m(closed_joints("pinch"))
    closed_gap = np.linalg.norm(closed["thumb"] - closed["index"])
    assert open_gap > 0.1 and closed_gap < 0.005
    # The gap shrinks steadily with the command: the optimiser's aperture knob.
    gaps = [
        np.linalg.norm(
            np.subtract(
                *[tips_m(joints_from_command_np("pinch", [c]))[f] for f in ("thumb", "index")]
            )
        )
        for c in np.linspace(0.0, 1.0, 6)
    ]
    assert np.all(np.diff(gaps) < 0)


def test_closing_brings_the_relevant_fingertips_together():
    def mean_gap(name: str, joints: np.ndarray, fingers: tuple[str, ...]) -> float:
        tips = tips_m(joints)
        return float(np.mean([np.linalg.norm(tips["thumb"] - tips[f]) for f in fingers]))

    checks = {
        "tripod": ("index", "middle"),
        "cylindrical": ("index", "middle"),
        "lumbrical": ("index", "middle"),
    }
    for name, fingers in checks.items():
        opened = mean_gap(name, open_joints(name), fingers)
        closed = mean_gap(name, closed_joints(name), fingers)
        assert closed < 0.6 * opened, name
    # A cylindrical wrap curls all four fingertips in toward the palm.
    opened, closed = tips_m(open_joints("cylindrical")), tips_m(closed_joints("cylindrical"))
    for finger in ("index", "middle", "ring", "little"):
        assert np.linalg.norm(closed[finger] - PALM_ORIGIN_BASE_M) < 0.4 * np.linalg.norm(
            opened[finger] - PALM_ORIGIN_BASE_M
        )
    tripod = tips_m(closed_joints("tripod"))
    for finger in ("index", "middle"):
        assert np.linalg.norm(tripod["thumb"] - tripod[finger]) < 0.02  # tips touch (r = 10 mm)
    # A hook curls the four fingertips back toward the palm; the thumb stays put.
    opened, closed = tips_m(open_joints("hook")), tips_m(closed_joints("hook"))
    for finger in ("index", "middle", "ring", "little"):
        assert closed[finger][2] < opened[finger][2] - 0.05
    np.testing.assert_allclose(opened["thumb"], closed["thumb"])


@pytest.mark.parametrize("name", PRIMITIVES)
def test_torch_matches_numpy_and_is_differentiable(name):
    k = command_dim(name)
    commands = torch.rand(8, k, dtype=torch.float64) * 0.8 + 0.1
    joints = joints_from_command(name, commands)
    np.testing.assert_allclose(joints.numpy(), joints_from_command_np(name, commands.numpy()))
    assert torch.autograd.gradcheck(
        lambda c: joints_from_command(name, c), (commands.clone().requires_grad_(True),)
    )
    single = joints_from_command(name, commands.float())
    assert single.dtype == torch.float32
    with pytest.raises(ValueError, match=name):
        joints_from_command(name, torch.zeros(2, k + 1))


@pytest.mark.parametrize("name", PRIMITIVES)
def test_commands_are_recovered_from_joints(name):
    commands = np.random.default_rng(1).uniform(size=(20, command_dim(name)))
    joints = joints_from_command_np(name, commands)
    np.testing.assert_allclose(command_from_joints_np(name, joints), commands, atol=1e-12)
