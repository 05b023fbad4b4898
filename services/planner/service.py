"""Planner service, Zenoh endpoints: grasp initialisation, optimisation, the robot's entry.

Verbs (contracts in `lensdff.shared.verbs`):
- `sample`: the normal-based grasp sampler alone (the paper's sampler baseline).
- `optimize`: feature-matching optimisation on given demo and test fields.
- `grasp`: what a robot calls. Perception on the first view (the next on `not_found`),
  distill for demo retrieval and alignment, then optimisation (`lensdff.planner.grasp`);
  ranked grasps with the time of each stage and the view used. If perception or distill
  cannot be reached, the reply is a typed `unavailable` naming it, within this request's
  budget.

Settings: `LENSDFF_PLANNER_<FIELD>` (`lensdff.planner.config`), read when the service is
built, before it opens its Zenoh session. The process's torch intra-op threads are set
then, once (`intra_op_threads`): no request changes them under another.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import torch
from lensdff.planner.config import PlannerConfig, planner_config
from lensdff.planner.grasp import (
    cloud_field,
    demo_grasp_of,
    field_of,
    grasp,
    plan_grasps,
    request_config,
    sample_only,
)
from lensdff.planner.optimize import PlannedGrasp
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import (
    BadRequestError,
    LensdffError,
    NotFoundError,
    RequestTimeoutError,
    UnavailableError,
)
from lensdff.shared.messages import (
    Grasp,
    GraspReply,
    GraspRequest,
    Message,
    OptimizeRequest,
    SampleRequest,
)
from lensdff.shared.runtime import Service, run_service
from lensdff.shared.settings import SettingsError

# How long `grasp` waits for each call to perception and distill.
CALL_TIMEOUT_S = 30.0


def grasps_of(ranked: list[PlannedGrasp], demo_id: str | None) -> list[Grasp]:
    """Planned grasps -> wire grasps, with their energy terms."""
    grasps = []
    for g in ranked:
        terms = {"feat": g.e_feat, "norm": g.e_norm, "collision": g.e_collision}
        grasps.append(
            Grasp(
                primitive=g.primitive,
                T_world_palm=np.asarray(g.T_world_palm, dtype=np.float64),
                joints_pre_rad=np.asarray(g.joints_pre, dtype=np.float64),
                joints_target_rad=np.asarray(g.joints_target, dtype=np.float64),
                energy=None if g.energy is None else float(g.energy),
                energy_terms={k: float(v) for k, v in terms.items() if v is not None},
                demo_id=demo_id,
            )
        )
    return grasps


def intra_op_threads(setting: int, workers: int, cores: int | None = None) -> int:
    """The planner's torch intra-op threads: `setting` if not 0, else the process's cores
    shared among its `workers` worker threads, at least 1 each, so that the requests the
    workers run at once do not oversubscribe the cores."""
    if setting > 0:
        return setting
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, (cores or 1) // max(1, workers))


def check_device(device: str) -> None:
    """SettingsError unless torch can run on `device` (cpu, cuda, cuda:N)."""
    if device == "cpu":
        return
    if not torch.cuda.is_available():
        raise SettingsError(
            f"LENSDFF_PLANNER_DEVICE={device} but this torch build sees no CUDA device"
            f" (torch {torch.__version__}); use cpu, or a CUDA build of torch on a GPU host"
        )
    index = torch.device(device).index
    if index is not None and index >= torch.cuda.device_count():
        raise SettingsError(
            f"LENSDFF_PLANNER_DEVICE={device} but only {torch.cuda.device_count()} CUDA"
            " device(s) are visible"
        )


class PlannerService(Service):
    name = "planner"

    def __init__(self, settings: RuntimeSettings, config: PlannerConfig | None = None) -> None:
        super().__init__(settings)
        # SettingsError (a ValueError) on a bad LENSDFF_PLANNER_* value: `run_service`
        # stops the process with its message before any session is opened.
        self.config = config or planner_config()
        check_device(self.config.device)
        torch.set_num_threads(intra_op_threads(self.config.torch_threads, settings.workers))
        self.serve("sample", self.sample)
        self.serve("optimize", self.optimize)
        self.serve("grasp", self.grasp)

    def backends(self) -> dict[str, str]:
        c = self.config
        return {
            "optimiser": f"adam lr={c.lr:g} x{c.iterations}",
            "halving": (
                f"keep {c.halving_keep:g} after {','.join(map(str, c.halving_rungs))}"
                if c.halving_rungs
                else "off"
            ),
            "device": c.device,
            "torch_threads": str(torch.get_num_threads()),
            "initial_grasps": f"{c.initial_per_grasp} per returned grasp",
            "approach_rise_ranked_last": f"> {c.max_approach_rise:g}",
            "collision_penalty": "on" if c.use_collision else "off",
        }

    # ---- verbs ---------------------------------------------------------------------
    def sample(self, request: SampleRequest) -> GraspReply:
        started = time.perf_counter()
        ranked = sample_only(
            cloud_field(request.points_world, request.normals_world),
            request.primitive,
            replace(self.config, n_init=request.num_grasps, seed=request.seed),
            table_z=request.table_z_m,
        )
        return GraspReply(
            grasps=grasps_of(ranked, None),
            timings_s={"sampling": time.perf_counter() - started},
        )

    def optimize(self, request: OptimizeRequest) -> GraspReply:
        started = time.perf_counter()
        ranked = plan_grasps(
            field_of(request.demo_field, "demo_field"),
            demo_grasp_of(request.demo_grasp),
            field_of(request.test_field, "test_field"),
            request.primitive,
            request.num_grasps,
            request_config(self.config, request.seed),
            table_z=request.table_z_m,
        )
        return GraspReply(
            grasps=grasps_of(ranked, request.demo_grasp.demo_id),
            timings_s={"optimisation": time.perf_counter() - started},
        )

    def grasp(self, request: GraspRequest) -> GraspReply:
        plan = grasp(request, self.config, self._call)
        return GraspReply(
            grasps=grasps_of(plan.grasps, plan.demo_id),
            view_index=plan.view_index,
            demo_id=plan.demo_id,
            similarity=plan.similarity,
            timings_s=plan.timings_s,
            skipped_views=plan.skipped_views,
        )

    # ---- calls to the other services ---------------------------------------------------
    def _call(self, service: str, verb: str, message: Message) -> Message:
        """One request to perception or distill, its errors named after where they came
        from (`unavailable` when the service cannot be reached in time)."""
        try:
            return self.client.request(service, verb, message, timeout_s=CALL_TIMEOUT_S)
        except (UnavailableError, RequestTimeoutError) as error:
            raise UnavailableError(
                f"{service} is unavailable for {service}/{verb}: {error.message}",
                details={"service": service, "verb": verb},
            ) from None
        except BadRequestError as error:
            # The planner built this request: a refusal is about the caller's data (an
            # unusable view, a prompt), passed on with where it came from.
            raise BadRequestError(
                f"{service}/{verb}: {error.message}", details=error.details
            ) from None
        except NotFoundError:
            raise
        except LensdffError as error:
            raise type(error)(f"{service}/{verb}: {error.message}", details=error.details) from None


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(PlannerService, argv)


if __name__ == "__main__":
    sys.exit(main())
