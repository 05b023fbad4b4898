"""Grasp trials in real PyBullet physics: what holds, what does not, what is flagged."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pybullet
import pytest
from grasps import can_wrap
from lensdff.evaluator.config import EvaluatorConfig, TrialProtocol
from lensdff.evaluator.service import check_grasps, check_target
from lensdff.evaluator.trials import run_trial
from lensdff.shared.errors import BadRequestError
from lensdff.shared.messages import Scene
from lensdff.shared.sim.scene import make_scene

PROTOCOL = TrialProtocol()


@pytest.fixture(scope="module")
def can_scene() -> Scene:
    return make_scene(3, ["soup can"], n_objects=1)


@pytest.fixture(scope="module")
def client() -> Iterator[int]:
    client_id = pybullet.connect(pybullet.DIRECT)
    yield client_id
    pybullet.disconnect(physicsClientId=client_id)


def test_known_good_wrap_holds_three_seconds(can_scene: Scene, client: int) -> None:
    result = run_trial(can_scene, "soup can", can_wrap(can_scene), PROTOCOL, client)
    assert result.held_s == pytest.approx(PROTOCOL.hold_duration_s)
    assert all(result.held_over_s.values())
    assert result.contacts_at_gravity >= PROTOCOL.contact_threshold
    assert not result.pregrasp_penetration


def test_same_wrap_ten_centimetres_away_scores_zero(can_scene: Scene, client: int) -> None:
    grasp = can_wrap(can_scene, offset_world=np.array([-0.10, 0.0, 0.0]))
    result = run_trial(can_scene, "soup can", grasp, PROTOCOL, client)
    assert result.held_s == 0.0
    assert not any(result.held_over_s.values())
    assert result.contacts_at_gravity == 0


def test_grasp_inside_the_table_is_flagged(can_scene: Scene, client: int) -> None:
    grasp = can_wrap(can_scene, offset_world=np.array([0.0, 0.0, -0.08]))
    assert run_trial(can_scene, "soup can", grasp, PROTOCOL, client).pregrasp_penetration


def test_trials_are_deterministic(can_scene: Scene, client: int) -> None:
    grasp = can_wrap(can_scene, offset_world=np.array([0.0, 0.004, 0.0]))
    first = run_trial(can_scene, "soup can", grasp, PROTOCOL, client)
    assert run_trial(can_scene, "soup can", grasp, PROTOCOL, client) == first


def test_joints_out_of_limits_and_unknown_targets_are_bad_requests(can_scene: Scene) -> None:
    grasp = can_wrap(can_scene)
    joints = grasp.joints_target_rad.copy()
    joints[4] = 2.5  # index j1 beyond 85 degrees
    with pytest.raises(BadRequestError, match="index_j1"):
        check_grasps([grasp, grasp.model_copy(update={"joints_target_rad": joints})])
    with pytest.raises(BadRequestError, match="not in scene"):
        check_target(can_scene, "mug")


def test_protocol_constants_come_from_one_config() -> None:
    config = EvaluatorConfig.from_env(
        {"LENSDFF_EVAL_WORKERS": "2", "LENSDFF_EVAL_HOLD_DURATION_S": "2.5"}
    )
    assert config.workers == 2 and config.protocol.hold_duration_s == 2.5
    assert config.protocol.time_step_s == pytest.approx(1 / 240)
