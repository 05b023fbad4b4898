"""The evaluator's simulation worker processes: scenes, rendered views, trials, pictures.

PyBullet work never runs on the service's threads: each job below runs in a worker
process of a `SimulationPool` (spawned, never forked: a forked child cannot use the
parent's Zenoh session). Every job builds its world in a fresh headless PyBullet client,
so a result depends only on its inputs, not on the worker count or on which jobs ran
before.

Each job runs within the deadline of the request it serves: the pool passes the handler's
deadline (`lensdff.shared.deadline.current()`, a monotonic instant, the same clock in
every process of the host) to the worker, where a trial checks it between simulation
steps, and the handler stops waiting at it, cancelling the jobs not yet started. So an
expired `evaluate` frees its service worker at once and the trial workers within a step.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeoutError
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any, Literal

from lensdff.evaluator.config import TrialProtocol
from lensdff.shared import deadline as request_deadline
from lensdff.shared.errors import RequestTimeoutError, UnavailableError
from lensdff.shared.messages import Grasp, GraspResult, Observation, Scene

if TYPE_CHECKING:  # the service process itself never imports PyBullet
    from lensdff.evaluator.render import GraspPicture


def _init_worker() -> None:
    import pybullet  # noqa: F401  (import once per worker, not per job)


class SimulationPool:
    """`workers` spawned processes; one that dies is replaced with the whole pool."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._executor = self._new_executor()

    def _new_executor(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
        )

    def map(
        self, job: Callable[..., Any], *arguments: Iterable[Any], what: str = "jobs"
    ) -> list[Any]:
        """`[job(*args) for args in zip(*arguments)]`, spread over the workers, in order,
        within the deadline of the request being served (`RequestTimeoutError` past it,
        naming how many of the `what` were done)."""
        deadline = request_deadline.current()
        try:
            futures = [
                self._executor.submit(_within_deadline, deadline, job, *args)
                for args in zip(*arguments, strict=True)
            ]
            try:
                return [
                    self._result(future, deadline, done, len(futures), what)
                    for done, future in enumerate(futures)
                ]
            finally:
                for future in futures:  # those not started yet: the workers are free sooner
                    future.cancel()
        except BrokenProcessPool:
            # A worker died (out of memory, killed): start a fresh pool for the next call.
            self._executor = self._new_executor()
            raise UnavailableError(
                "a simulation worker died during this request; the pool was restarted, "
                "retry the request"
            ) from None

    @staticmethod
    def _result(future: Future, deadline: float | None, done: int, total: int, what: str) -> Any:
        timeout_s = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            return future.result(timeout=timeout_s)
        except FutureTimeoutError:
            raise RequestTimeoutError(
                f"the request ran past its deadline and was stopped after {done} of {total} "
                f"{what}; send it with a longer timeout_s or ask for fewer {what}"
            ) from None

    def shutdown(self, wait: bool = False) -> None:
        self._executor.shutdown(wait=wait, cancel_futures=True)


# ---- jobs (top-level functions: they are pickled to the workers by name) -----------------
def _within_deadline(deadline: float | None, job: Callable[..., Any], *args: Any) -> Any:
    """Run `job` in a worker under the request's deadline (a job queued past it: not run)."""
    with request_deadline.within(deadline):
        request_deadline.check_deadline("before its simulation started")
        return job(*args)


def make_scene_job(seed: int, objects: list[str] | None, n_objects: int) -> Scene:
    from lensdff.shared.sim.scene import make_scene

    return make_scene(seed, objects, n_objects=n_objects)


def observe_job(
    scene: Scene,
    view_set: Literal["demo", "test"],
    target: str | None,
    width: int,
    height: int,
    depth_noise: bool,
    noise_seed: int,
) -> list[Observation]:
    """Demo views circling `target` (given), or the ordered test views toward `target`
    (or the middle of the table), each `width` x `height` pixels."""
    from lensdff.shared.sim.camera import CameraIntrinsics, DepthNoise, demo_views, observe
    from lensdff.shared.sim.camera import test_views as wrist_views

    camera = CameraIntrinsics.d435(width, height)
    if view_set == "demo":
        assert target is not None, "demo views circle a target"
        poses = demo_views(scene, target, camera=camera)
    else:
        poses = wrist_views(scene, target, camera=camera)
    noise = DepthNoise() if depth_noise else None
    return observe(scene, poses, camera, depth_noise=noise, noise_seed=noise_seed)


def trial_job(scene: Scene, target: str, grasp: Grasp, protocol: TrialProtocol) -> GraspResult:
    from lensdff.evaluator.trials import WorldCache, run_trial

    # A fresh world per trial, never one restored from a saved state.
    # Chosen by measurement: docs/experiments/2026-12-13-evaluator-trial-worlds.md.
    worlds = WorldCache(max_worlds=1, visual=False)  # simulated, never rendered
    try:
        return run_trial(scene, target, grasp, protocol, worlds)
    finally:
        worlds.close()


def render_job(
    scene: Scene,
    target: str,
    grasp: Grasp,
    width: int,
    height: int,
    settle: bool,
    with_hand: bool,
    protocol: TrialProtocol,
) -> GraspPicture:
    from lensdff.evaluator.render import render_grasp_view

    return render_grasp_view(
        scene, target, grasp, width, height, settle, with_hand=with_hand, protocol=protocol
    )
