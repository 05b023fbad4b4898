"""Successive halving in the optimiser, the planner's threads and its device setting."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from lensdff.planner import grasp as grasp_module
from lensdff.planner import optimize as optimize_module
from lensdff.planner.config import PlannerConfig, planner_config
from lensdff.planner.grasp import plan_grasps
from lensdff.planner.optimize import optimize
from lensdff.planner.service import check_device, intra_op_threads
from lensdff.shared.errors import BadRequestError
from lensdff.shared.settings import SettingsError
from test_optimize import height_field, wrap_demo
from test_sampler import can_cloud

HALVING = PlannerConfig(iterations=60, n_init=16, halving_rungs=(10, 20, 40))


@pytest.fixture(scope="module")
def can():
    """A can cloud with a height field and a wrap demo grasp (as test_optimize's)."""
    points, normals = can_cloud(3000)
    return height_field(points, normals), wrap_demo(np.array([0.0, 0.0, 0.05]))


def _poses(grasps) -> np.ndarray:
    return np.stack([g.T_world_palm for g in grasps])


def test_a_cut_that_keeps_every_grasp_changes_nothing(can, monkeypatch) -> None:
    """The cut carries each kept grasp's parameters, Adam moments and step count and its
    neighbours over: narrowing to the whole batch gives the uncut run's grasps."""
    field, demo = can
    uncut = optimize(
        field, demo, field, "cylindrical", dataclasses.replace(HALVING, halving_rungs=())
    )
    cuts = []

    def keep_all(objective, state, survivors):
        cuts.append(len(state.command))
        return torch.arange(len(state.command))

    monkeypatch.setattr(optimize_module, "cut_survivors", keep_all)
    narrowed = optimize(field, demo, field, "cylindrical", HALVING, survivors=1)
    assert cuts == [16, 16, 16]
    np.testing.assert_allclose(
        [g.energy for g in narrowed], [g.energy for g in uncut], rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(_poses(narrowed), _poses(uncut), atol=1e-5)


def test_halving_keeps_the_better_grasps_and_optimises_them_as_the_whole_batch_would(can) -> None:
    field, demo = can
    uncut = optimize(
        field, demo, field, "cylindrical", dataclasses.replace(HALVING, halving_rungs=())
    )
    halved = optimize(field, demo, field, "cylindrical", HALVING, survivors=3)
    # 16 -> 8 -> 4 -> 3 (never fewer than `survivors`).
    assert len(halved) == 3
    # Each grasp that ran to the end is the uncut run's grasp of the same start: a grasp's
    # trajectory does not depend on the rest of the batch.
    uncut_poses = _poses(uncut)
    for grasp in halved:
        gaps = np.abs(uncut_poses - grasp.T_world_palm).max(axis=(1, 2))
        twin = uncut[int(np.argmin(gaps))]
        assert gaps.min() < 1e-4
        assert grasp.energy == pytest.approx(twin.energy, rel=1e-4, abs=1e-6)
    # Without `survivors` (a direct call) nothing is cut.
    assert len(optimize(field, demo, field, "cylindrical", HALVING)) == 16


def test_the_service_path_cuts_to_its_survivors_per_grasp(can, monkeypatch) -> None:
    field, demo = can
    finished = []

    def counted(*args, **kwargs):
        result = optimize(*args, **kwargs)
        finished.append(len(result))
        return result

    monkeypatch.setattr(grasp_module, "optimize", counted)
    config = dataclasses.replace(HALVING, initial_per_grasp=8, survivors_per_grasp=2)
    best = plan_grasps(field, demo, field, "cylindrical", 2, config)
    # 2 x 8 = 16 initial grasps -> 8 -> 4, then never fewer than 2 x 2.
    assert finished == [4]
    assert len(best) == 2 and all(g.energy is not None for g in best)


def test_bad_halving_settings_are_refused() -> None:
    with pytest.raises(BadRequestError, match="halving_rungs"):
        PlannerConfig(halving_rungs=(20, 10))
    with pytest.raises(BadRequestError, match="halving_keep"):
        PlannerConfig(halving_keep=0.0)
    with pytest.raises(SettingsError, match="LENSDFF_PLANNER_HALVING_KEEP"):
        planner_config({"LENSDFF_PLANNER_HALVING_KEEP": "1.5"})
    assert planner_config({"LENSDFF_PLANNER_HALVING_RUNGS": ""}).halving_rungs == ()
    assert planner_config({"LENSDFF_PLANNER_HALVING_RUNGS": "5, 30"}).halving_rungs == (5, 30)
    with pytest.raises(SettingsError, match="LENSDFF_PLANNER_DEVICE"):
        planner_config({"LENSDFF_PLANNER_DEVICE": "gpu"})


def test_threads_are_the_cores_shared_among_the_workers() -> None:
    assert intra_op_threads(0, workers=2, cores=2) == 1
    assert intra_op_threads(0, workers=1, cores=2) == 2
    assert intra_op_threads(0, workers=4, cores=2) == 1
    assert intra_op_threads(0, workers=2, cores=16) == 8
    assert intra_op_threads(3, workers=2, cores=16) == 3


def test_a_request_leaves_the_process_threads_alone(can, monkeypatch) -> None:
    """Two workers optimise at once: neither may change the thread count under the other."""
    field, demo = can

    def refuse(_count: int) -> None:
        raise AssertionError("optimize changed the process's torch threads")

    monkeypatch.setattr(torch, "set_num_threads", refuse)
    optimize(field, demo, field, "cylindrical", dataclasses.replace(HALVING, iterations=5))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this torch build sees a CUDA device")
def test_a_cuda_device_without_cuda_is_refused_at_start() -> None:
    with pytest.raises(SettingsError, match="sees no CUDA device"):
        check_device("cuda")
    check_device("cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none visible)")
def test_the_optimisation_on_cuda_matches_the_cpu(can) -> None:
    field, demo = can
    config = dataclasses.replace(HALVING, iterations=40)
    scene = np.array([[0.08, 0.0, 0.05], [0.0, 0.08, 0.05]], dtype=np.float32)
    on_cpu = optimize(field, demo, field, "cylindrical", config, 0.0, scene, survivors=4)
    on_gpu = optimize(
        field,
        demo,
        field,
        "cylindrical",
        dataclasses.replace(config, device="cuda"),
        0.0,
        scene,
        survivors=4,
    )
    np.testing.assert_allclose(
        [g.energy for g in on_gpu], [g.energy for g in on_cpu], rtol=1e-3, atol=1e-5
    )
    np.testing.assert_allclose(_poses(on_gpu), _poses(on_cpu), atol=1e-3)


def test_the_optimisation_stops_at_the_request_deadline(can) -> None:
    """Past the request's deadline the loop stops with the typed timeout, freeing the worker."""
    import time

    from lensdff.shared.deadline import within
    from lensdff.shared.errors import RequestTimeoutError

    field, demo = can
    started = time.monotonic()
    with within(started + 0.3), pytest.raises(RequestTimeoutError, match="optimising"):
        optimize(
            field, demo, field, "cylindrical", dataclasses.replace(HALVING, iterations=100_000)
        )
    assert time.monotonic() - started < 2.0
