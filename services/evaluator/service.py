"""Evaluator service, Zenoh endpoints: PyBullet scenes, rendered views, grasp trials and
grasp pictures.

Every verb's simulation runs in the worker processes of `workers.SimulationPool`, never on
the service's threads; this module checks the requests (`checks.py`) and turns messages
into jobs and jobs' results into replies.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from lensdff.evaluator.checks import check_grasps, check_target
from lensdff.evaluator.config import EvaluatorSettings
from lensdff.evaluator.workers import (
    SimulationPool,
    make_scene_job,
    observe_job,
    render_job,
    trial_job,
)
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import BadRequestError
from lensdff.shared.messages import (
    EvaluateReply,
    EvaluateRequest,
    ObserveReply,
    ObserveRequest,
    RenderReply,
    RenderRequest,
    SceneReply,
    SceneRequest,
)
from lensdff.shared.runtime import Service, run_service
from lensdff.shared.settings import load_settings


class EvaluatorService(Service):
    name = "evaluator"

    def __init__(self, settings: RuntimeSettings, config: EvaluatorSettings | None = None) -> None:
        # Read first: a bad LENSDFF_EVAL_* stops the process before any worker or session.
        self.config = config or load_settings(EvaluatorSettings)
        self.protocol = self.config.protocol
        super().__init__(settings)
        self.pool = SimulationPool(self.config.workers)
        self.serve("scene", self.scene)
        self.serve("observe", self.observe)
        self.serve("evaluate", self.evaluate)
        self.serve("render", self.render)

    def backends(self) -> dict[str, str]:
        return {"simulator": "pybullet", "trial_workers": str(self.config.workers)}

    def scene(self, request: SceneRequest) -> SceneReply:
        (scene,) = self.pool.map(
            make_scene_job, [request.seed], [request.objects], [request.n_objects]
        )
        return SceneReply(scene=scene)

    def observe(self, request: ObserveRequest) -> ObserveReply:
        if request.target is not None:
            check_target(request.scene, request.target)
        elif request.view_set == "demo":
            raise BadRequestError("demo views circle a target: give `target`")
        (observations,) = self.pool.map(
            observe_job,
            [request.scene],
            [request.view_set],
            [request.target],
            [request.width],
            [request.height],
            [request.depth_noise],
            [request.noise_seed],
        )
        return ObserveReply(observations=observations)

    def evaluate(self, request: EvaluateRequest) -> EvaluateReply:
        check_target(request.scene, request.target)
        check_grasps(request.grasps, self.protocol.joint_limit_tolerance_rad)
        count = len(request.grasps)
        results = self.pool.map(
            trial_job,
            [request.scene] * count,
            [request.target] * count,
            request.grasps,
            [self.protocol] * count,
            what="trials",
        )
        return EvaluateReply(results=results)

    def render(self, request: RenderRequest) -> RenderReply:
        # The target is resolved in the worker as `lensdff render-grasp` resolves it (a
        # name, or a category or alias only one object has); unknown: a bad request.
        check_grasps([request.grasp], self.protocol.joint_limit_tolerance_rad)
        (picture,) = self.pool.map(
            render_job,
            [request.scene],
            [request.target],
            [request.grasp],
            [request.width],
            [request.height],
            [request.settle],
            [request.with_hand],
            [self.protocol],
        )
        return RenderReply(rgb=picture.rgb, contacts=picture.contacts)

    def close(self) -> None:
        """Stop the worker processes and wait for them (a service used without `run`)."""
        self.pool.shutdown(wait=True)

    def run(self) -> None:
        try:
            super().run()
        finally:
            self.pool.shutdown(wait=False)


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(EvaluatorService, argv)


if __name__ == "__main__":
    sys.exit(main())
