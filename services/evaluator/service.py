"""Evaluator service, Zenoh endpoints: PyBullet scenes, rendered views and grasp trials.

Trials and renders run in worker processes (spawned, never forked: a forked child cannot
use the parent's Zenoh session). Every trial builds its world in a fresh headless
PyBullet client, so a result depends only on its inputs, not on the worker count or on
which trials ran before.
"""

from __future__ import annotations

import logging
import multiprocessing
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np
from lensdff.evaluator.config import EvaluatorConfig, TrialProtocol
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import BadRequestError, UnavailableError
from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_NAMES, JOINT_UPPER_RAD
from lensdff.shared.messages import (
    EvaluateReply,
    EvaluateRequest,
    Grasp,
    GraspResult,
    Observation,
    ObserveReply,
    ObserveRequest,
    Scene,
    SceneReply,
    SceneRequest,
)
from lensdff.shared.runtime import Service, run_service

log = logging.getLogger(__name__)


# ---- worker processes -------------------------------------------------------------------
def _init_worker() -> None:
    import pybullet  # noqa: F401  (import once per worker, not per trial)


def _trial(scene: Scene, target: str, grasp: Grasp, protocol: TrialProtocol) -> GraspResult:
    from lensdff.evaluator.trials import WorldCache, run_trial

    # A fresh world per trial: a world reused across trials (restoreState) was measured to
    # change 1 of 120 benchmark outcomes with the worker count (docs/evaluation.md, Speed).
    worlds = WorldCache(max_worlds=1, visual=False)  # simulated, never rendered
    try:
        return run_trial(scene, target, grasp, protocol, worlds)
    finally:
        worlds.close()


def _observe(request: ObserveRequest) -> list[Observation]:
    from lensdff.shared.sim.camera import CameraIntrinsics, DepthNoise, demo_views, observe
    from lensdff.shared.sim.camera import test_views as wrist_views

    camera = CameraIntrinsics.d435(request.width, request.height)
    if request.view_set == "demo":
        if request.target is None:
            raise BadRequestError("demo views circle a target: give `target`")
        poses = demo_views(request.scene, request.target, camera=camera)
    else:
        poses = wrist_views(request.scene, request.target, camera=camera)
    noise = DepthNoise() if request.depth_noise else None
    return observe(request.scene, poses, camera, depth_noise=noise, noise_seed=request.noise_seed)


def _make_scene(request: SceneRequest) -> Scene:
    from lensdff.shared.sim.scene import make_scene

    return make_scene(request.seed, request.objects, n_objects=request.n_objects)


# ---- validation that needs no simulator ---------------------------------------------------
def check_grasps(grasps: Sequence[Grasp], tolerance_rad: float) -> None:
    """Joints within the hand's limits, give or take `tolerance_rad` (NaN, inf and
    non-rigid poses fail in the message)."""
    for index, grasp in enumerate(grasps):
        for field in ("joints_pre_rad", "joints_target_rad"):
            joints = np.asarray(getattr(grasp, field))
            low = joints < JOINT_LOWER_RAD - tolerance_rad
            high = joints > JOINT_UPPER_RAD + tolerance_rad
            if low.any() or high.any():
                bad = [JOINT_NAMES[i] for i in np.flatnonzero(low | high)]
                raise BadRequestError(
                    f"grasp {index}: {field} outside the hand's joint limits at "
                    f"{', '.join(bad)} (limits in docs/primitives.md)"
                )


def check_target(scene: Scene, target: str) -> None:
    names = [item.name for item in scene.objects]
    if target not in names:
        raise BadRequestError(
            f"target {target!r} is not in scene {scene.scene_id!r}; it has "
            f"{', '.join(names) or 'no objects'}"
        )


class EvaluatorService(Service):
    name = "evaluator"

    def __init__(self, settings: RuntimeSettings, config: EvaluatorConfig | None = None) -> None:
        super().__init__(settings)
        self.config = config or EvaluatorConfig.from_env()
        self._pool = self._new_pool()
        self.serve("scene", self.scene)
        self.serve("observe", self.observe)
        self.serve("evaluate", self.evaluate)

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.config.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
        )

    def backends(self) -> dict[str, str]:
        return {"simulator": "pybullet", "trial_workers": str(self.config.workers)}

    def _run(self, function, *iterables):  # type: ignore[no-untyped-def]
        try:
            return list(self._pool.map(function, *iterables))
        except BrokenProcessPool:
            # A worker died (out of memory, killed): start a fresh pool for the next call.
            self._pool = self._new_pool()
            raise UnavailableError(
                "a simulation worker died during this request; the pool was restarted, "
                "retry the request"
            ) from None

    def scene(self, request: SceneRequest) -> SceneReply:
        (scene,) = self._run(_make_scene, [request])
        return SceneReply(scene=scene)

    def observe(self, request: ObserveRequest) -> ObserveReply:
        if request.target is not None:
            check_target(request.scene, request.target)
        (observations,) = self._run(_observe, [request])
        return ObserveReply(observations=observations)

    def evaluate(self, request: EvaluateRequest) -> EvaluateReply:
        check_target(request.scene, request.target)
        check_grasps(request.grasps, self.config.protocol.joint_limit_tolerance_rad)
        count = len(request.grasps)
        results = self._run(
            _trial,
            [request.scene] * count,
            [request.target] * count,
            request.grasps,
            [self.config.protocol] * count,
        )
        return EvaluateReply(results=results)

    def run(self) -> None:
        try:
            super().run()
        finally:
            self._pool.shutdown(wait=False, cancel_futures=True)


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(EvaluatorService, argv)


if __name__ == "__main__":
    sys.exit(main())
