"""Grasp trials in real PyBullet physics: what holds, what does not, what is flagged."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from grasps import can_wrap
from lensdff.evaluator.checks import check_grasps, check_target
from lensdff.evaluator.config import TrialProtocol
from lensdff.evaluator.trials import WorldCache, run_trial
from lensdff.evaluator.workers import SimulationPool, trial_job
from lensdff.shared.codec import encode_frame
from lensdff.shared.deadline import within
from lensdff.shared.errors import BadRequestError, RequestTimeoutError
from lensdff.shared.messages import EvaluateReply, GraspResult, Scene
from lensdff.shared.sim.scene import make_scene

PROTOCOL = TrialProtocol()


@pytest.fixture(scope="module")
def can_scene() -> Scene:
    return make_scene(3, ["soup can"], n_objects=1)


@pytest.fixture(scope="module")
def worlds() -> Iterator[WorldCache]:
    cache = WorldCache(max_worlds=2)
    yield cache
    cache.close()


def test_known_good_wrap_holds_three_seconds(can_scene: Scene, worlds: WorldCache) -> None:
    result = run_trial(can_scene, "soup can", can_wrap(can_scene), PROTOCOL, worlds)
    assert result.held_s == pytest.approx(PROTOCOL.hold_duration_s)
    assert all(result.held_over_s.values())
    assert result.contacts_at_gravity >= PROTOCOL.contact_threshold
    assert not result.pregrasp_penetration


def test_same_wrap_ten_centimetres_away_scores_zero(can_scene: Scene, worlds: WorldCache) -> None:
    grasp = can_wrap(can_scene, offset_world=np.array([-0.10, 0.0, 0.0]))
    result = run_trial(can_scene, "soup can", grasp, PROTOCOL, worlds)
    assert result.held_s == 0.0
    assert not any(result.held_over_s.values())
    assert result.contacts_at_gravity == 0


def test_grasp_inside_the_table_is_flagged(can_scene: Scene, worlds: WorldCache) -> None:
    grasp = can_wrap(can_scene, offset_world=np.array([0.0, 0.0, -0.08]))
    assert run_trial(can_scene, "soup can", grasp, PROTOCOL, worlds).pregrasp_penetration


def test_a_palm_inside_the_target_is_flagged(can_scene: Scene, worlds: WorldCache) -> None:
    # The wrap moved 4 cm toward the can: the palm plate sits inside it.
    grasp = can_wrap(can_scene, offset_world=np.array([0.04, 0.0, 0.0]))
    result = run_trial(can_scene, "soup can", grasp, PROTOCOL, worlds)
    assert result.target_penetration and not result.pregrasp_penetration
    far = can_wrap(can_scene, offset_world=np.array([-0.25, 0.0, 0.0]))
    assert not run_trial(can_scene, "soup can", far, PROTOCOL, worlds).target_penetration


def test_a_held_grasp_reports_where_the_fingers_stopped(
    can_scene: Scene, worlds: WorldCache
) -> None:
    grasp = can_wrap(can_scene)
    result = run_trial(can_scene, "soup can", grasp, PROTOCOL, worlds)
    assert result.joints_at_contact_rad is not None
    # Stopped on the can: short of the closing target on the flexion joints (j1, j2).
    flexion = np.array([i % 3 != 0 for i in range(15)])
    stopped = result.joints_at_contact_rad[flexion]
    target = grasp.joints_target_rad[flexion]
    assert np.all(stopped <= target + 0.01)
    assert np.sum(stopped < target - 0.1) >= 4


def same(a: GraspResult, b: GraspResult) -> bool:
    """Equal to the last bit, arrays included (their wire bytes)."""
    return encode_frame(EvaluateReply(results=[a])) == encode_frame(EvaluateReply(results=[b]))


def test_a_trial_does_not_depend_on_the_trials_before_it(can_scene: Scene) -> None:
    """Same (scene, grasp) in a fresh cache, after other grasps, and after another scene's
    world pushed this one out of the cache: the same result, to the last bit."""
    grasp = can_wrap(can_scene, offset_world=np.array([0.0, 0.004, 0.0]))
    others = [can_wrap(can_scene), can_wrap(can_scene, offset_world=np.array([0.0, 0.0, 0.02]))]
    other_scene = make_scene(5, ["mug"], n_objects=1)
    fresh = WorldCache(max_worlds=1)
    try:
        first = run_trial(can_scene, "soup can", grasp, PROTOCOL, fresh)
        for other in others:
            run_trial(can_scene, "soup can", other, PROTOCOL, fresh)
        assert same(run_trial(can_scene, "soup can", grasp, PROTOCOL, fresh), first)
        run_trial(other_scene, "mug", others[0], PROTOCOL, fresh)  # evicts the can's world
        assert len(fresh) == 1
        assert same(run_trial(can_scene, "soup can", grasp, PROTOCOL, fresh), first)
    finally:
        fresh.close()


def test_a_world_without_render_meshes_gives_the_same_trials() -> None:
    """The service's trial worlds leave out the render meshes; the results must not move."""
    scene = make_scene(7, ["soup can", "mug", "pitcher"], n_objects=3)
    grasps = [
        can_wrap(scene, offset_world=offset)
        for offset in (np.zeros(3), np.array([0.0, 0.004, 0.0]), np.array([0.0, 0.0, 0.1]))
    ]
    results = {}
    for visual in (True, False):
        cache = WorldCache(max_worlds=1, visual=visual)
        try:
            results[visual] = [run_trial(scene, "soup can", g, PROTOCOL, cache) for g in grasps]
        finally:
            cache.close()
    assert all(same(a, b) for a, b in zip(results[True], results[False], strict=True))


def test_worlds_are_cached_per_scene(can_scene: Scene) -> None:
    cache = WorldCache(max_worlds=2)
    try:
        assert cache.get(can_scene) is cache.get(can_scene)
        T_moved = can_scene.objects[0].T_world_object.copy()
        T_moved[0, 3] += 0.01
        can = can_scene.objects[0].model_copy(update={"T_world_object": T_moved})
        moved = can_scene.model_copy(update={"objects": [can]})
        assert cache.get(moved) is not cache.get(can_scene) and len(cache) == 2
    finally:
        cache.close()


def test_joints_out_of_limits_and_unknown_targets_are_bad_requests(can_scene: Scene) -> None:
    grasp = can_wrap(can_scene)
    joints = grasp.joints_target_rad.copy()
    joints[4] = 2.5  # index j1 beyond 85 degrees
    with pytest.raises(BadRequestError, match="index_j1"):
        check_grasps(
            [grasp, grasp.model_copy(update={"joints_target_rad": joints})],
            TrialProtocol().joint_limit_tolerance_rad,
        )
    with pytest.raises(BadRequestError, match="not in scene"):
        check_target(can_scene, "mug")


def test_a_trial_past_the_requests_deadline_stops_within_a_step(
    can_scene: Scene, worlds: WorldCache
) -> None:
    """A held wrap simulates about a second; with 0.2 s left it stops with `timeout`."""
    started = time.monotonic()
    with within(started + 0.2), pytest.raises(RequestTimeoutError, match="past its deadline"):
        run_trial(can_scene, "soup can", can_wrap(can_scene), PROTOCOL, worlds)
    assert time.monotonic() - started < 0.4
    # The same cached world still serves the next trial, outside any request.
    assert run_trial(can_scene, "soup can", can_wrap(can_scene), PROTOCOL, worlds).held_s == 3.0


def test_an_expired_evaluate_frees_the_trial_workers(can_scene: Scene) -> None:
    """The pool stops waiting at the deadline and cancels the trials not yet started, and
    the running one, in its worker process, stops within a step: the next request's trial
    runs at once, not after the rest of the running trial (~2 s with a 6 s hold) nor after
    the cancelled ones."""
    pool = SimulationPool(1)
    long_hold = TrialProtocol(hold_duration_s=6.0)
    try:
        missed = can_wrap(can_scene, offset_world=np.array([-0.10, 0.0, 0.0]))
        pool.map(trial_job, [can_scene], ["soup can"], [missed], [PROTOCOL])  # warm the worker
        held = [can_wrap(can_scene)] * 10
        started = time.monotonic()
        with within(started + 0.5), pytest.raises(RequestTimeoutError, match=r"after 0 of 10"):
            pool.map(
                trial_job,
                [can_scene] * 10,
                ["soup can"] * 10,
                held,
                [long_hold] * 10,
                what="trials",
            )
        timed_out = time.monotonic()
        assert timed_out - started < 0.8
        (result,) = pool.map(trial_job, [can_scene], ["soup can"], [missed], [PROTOCOL])
        assert result.held_s == 0.0
        assert time.monotonic() - timed_out < 0.8
    finally:
        pool.shutdown(wait=True)
