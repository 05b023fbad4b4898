"""Planner service, Zenoh endpoints: grasp initialisation, optimisation, the robot's entry.

Verbs (contracts in `lensdff.shared.verbs`):
- `sample`: the normal-based grasp sampler alone (the paper's sampler baseline).
- `optimize`: feature-matching optimisation on given demo and test fields.
- `grasp`: what a robot calls. Perception on the first view (the next on `not_found`),
  distill for demo retrieval and alignment, then optimisation; ranked grasps with the time
  of each stage and the view used. If perception or distill cannot be reached, the reply
  is a typed `unavailable` naming it, within this request's budget.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import fields, replace
from typing import Any

import numpy as np
from lensdff.planner.obstacles import obstacle_points
from lensdff.planner.optimize import (
    DemoGrasp,
    PlannedGrasp,
    PlannerConfig,
    plan_grasps,
    sample_only,
)
from lensdff.shared import messages
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import (
    BadRequestError,
    LensdffError,
    NotFoundError,
    RequestTimeoutError,
    UnavailableError,
)
from lensdff.shared.grasping.features import FeatureField
from lensdff.shared.messages import (
    CLOUD_VOXEL_M,
    FieldReply,
    FieldRequest,
    Grasp,
    GraspReply,
    GraspRequest,
    ObjectCloud,
    OptimizeRequest,
    PerceiveReply,
    PerceiveRequest,
    SampleRequest,
)
from lensdff.shared.runtime import Service, run_service

log = logging.getLogger(__name__)

# How long `grasp` waits for each call to perception and distill.
CALL_TIMEOUT_S = 30.0


def planner_config_from_env(env: dict[str, str] | None = None) -> PlannerConfig:
    """`PlannerConfig` with `LENSDFF_PLANNER_<FIELD>` overrides of its scalar and name-list
    fields, e.g. LENSDFF_PLANNER_ITERATIONS=300, LENSDFF_PLANNER_USE_COLLISION=0,
    LENSDFF_PLANNER_PRESHAPE_OPEN_PRIMITIVES=tripod,hook."""
    env = dict(os.environ) if env is None else env
    defaults = PlannerConfig()
    overrides: dict[str, Any] = {}  # field name -> value of that field's type
    for item in fields(PlannerConfig):
        variable = f"LENSDFF_PLANNER_{item.name.upper()}"
        value = env.get(variable)
        current = getattr(defaults, item.name)
        if value is None or not isinstance(current, (bool, int, float, tuple)):
            continue
        try:
            if isinstance(current, tuple):  # names, comma-separated ("" for none)
                parts = tuple(part.strip() for part in value.split(","))
                overrides[item.name] = tuple(part for part in parts if part)
            elif isinstance(current, bool):
                overrides[item.name] = value.strip().lower() in ("1", "true", "yes", "on")
            elif isinstance(current, int):
                overrides[item.name] = int(value)
            elif isinstance(current, float):
                overrides[item.name] = float(value)
        except ValueError:
            kind = "an integer" if isinstance(current, int) else "a number"
            raise BadRequestError(f"{variable}: expected {kind}, got {value!r}") from None
    try:
        return replace(defaults, **overrides)
    except BadRequestError as error:
        names = ", ".join(f"LENSDFF_PLANNER_{name.upper()}" for name in overrides)
        raise BadRequestError(f"planner settings ({names}): {error.message}") from None


def field_of(message: messages.FeatureField, name: str) -> FeatureField:
    """Wire field -> the optimiser's field (typed bad_request if inconsistent)."""
    try:
        return FeatureField(
            points=message.points_world,
            normals=message.normals_world,
            scalars=message.scalars,
            direction=message.direction,
            features=None if message.features is None else message.features.astype(np.float32),
        )
    except BadRequestError as error:
        raise BadRequestError(f"{name}: {error.message}") from None


def cloud_field(points: np.ndarray, normals: np.ndarray | None) -> FeatureField:
    """A featureless field (the sampler needs geometry only)."""
    n = len(points)
    return FeatureField(
        points=points,
        normals=normals,
        scalars=np.zeros(n, np.float32),
        direction=np.ones(1, np.float32),
    )


def grasps_of(ranked: list[PlannedGrasp], demo_id: str | None) -> list[Grasp]:
    grasps = []
    for g in ranked:
        terms = {"feat": g.e_feat, "norm": g.e_norm, "collision": g.e_collision}
        grasps.append(
            Grasp(
                primitive=g.primitive,  # type: ignore[arg-type]
                T_world_palm=np.asarray(g.T_world_palm, dtype=np.float64),
                joints_pre_rad=np.asarray(g.joints_pre, dtype=np.float64),
                joints_target_rad=np.asarray(g.joints_target, dtype=np.float64),
                energy=None if g.energy is None else float(g.energy),
                energy_terms={k: float(v) for k, v in terms.items() if v is not None},
                demo_id=demo_id,
            )
        )
    return grasps


class PlannerService(Service):
    name = "planner"

    def __init__(self, settings: RuntimeSettings, config: PlannerConfig | None = None) -> None:
        super().__init__(settings)
        self.config = config or planner_config_from_env()
        self.serve("sample", self.sample)
        self.serve("optimize", self.optimize)
        self.serve("grasp", self.grasp)

    def backends(self) -> dict[str, str]:
        c = self.config
        return {
            "optimiser": f"adam lr={c.lr:g} x{c.iterations}",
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
        ranked = self._optimize(
            field_of(request.demo_field, "demo_field"),
            request.demo_grasp,
            field_of(request.test_field, "test_field"),
            request.primitive,
            request.num_grasps,
            request.seed,
            request.table_z_m,
        )
        return GraspReply(
            grasps=grasps_of(ranked, request.demo_grasp.demo_id),
            timings_s={"optimisation": time.perf_counter() - started},
        )

    def grasp(self, request: GraspRequest) -> GraspReply:
        started = time.perf_counter()
        timings: dict[str, float] = {}
        perceived, view_index, skipped = self._perceive(request, timings)
        clouds = [perceived.cloud]
        if request.fuse_views:
            t0 = time.perf_counter()
            clouds += self._perceive_rest(request, view_index, skipped)
            timings["perception_extra_views"] = time.perf_counter() - t0
        if request.sampler_only:
            t0 = time.perf_counter()
            ranked = sample_only(
                cloud_field(perceived.cloud.points_world, perceived.cloud.normals_world),
                request.primitive,
                replace(self.config, n_init=request.num_grasps, seed=request.seed),
                table_z=request.table_z_m,
            )
            timings["sampling"] = time.perf_counter() - t0
            timings["transport"] = timings["perception_transport"]
            timings["total"] = time.perf_counter() - started
            return GraspReply(
                grasps=grasps_of(ranked, None),
                view_index=view_index,
                timings_s=timings,
                skipped_views=skipped,
            )
        t0 = time.perf_counter()
        field = self._call(
            "distill",
            "field",
            FieldRequest(
                primitive=request.primitive,
                backend=perceived.backend,
                test_views=clouds,
                test_language_feature=perceived.language_feature,
                mode=request.mode,
                voxel_m=CLOUD_VOXEL_M,
                tau=request.tau,
                demo_id=request.demo_id,
                retrieval=request.retrieval,
                exclude_objects=request.exclude_objects,
                demo_view=request.demo_view,
            ),
        )
        assert isinstance(field, FieldReply)
        timings["distill_call"] = time.perf_counter() - t0
        timings.update({f"distill_{k}": v for k, v in field.timings_s.items()})
        timings["distill_transport"] = max(
            0.0, timings["distill_call"] - field.timings_s.get("total", timings["distill_call"])
        )
        timings["alignment"] = field.timings_s.get("align", 0.0)
        t0 = time.perf_counter()
        collision = self._collision_on(request.collision)
        obstacles = None
        if collision:
            # The rest of the view the target was found in: neighbours to keep clear of.
            obstacles = obstacle_points(
                request.observations[view_index], perceived.cloud.points_world, request.table_z_m
            )
            timings["obstacles"] = time.perf_counter() - t0
        ranked = self._optimize(
            field_of(field.demo_field, "demo field"),
            field.demo_grasp,
            field_of(field.test_field, "test field"),
            request.primitive,
            request.num_grasps,
            request.seed,
            request.table_z_m,
            collision,
            obstacles,
        )
        timings["optimisation"] = time.perf_counter() - t0
        timings["transport"] = timings["perception_transport"] + timings["distill_transport"]
        timings["total"] = time.perf_counter() - started
        return GraspReply(
            grasps=grasps_of(ranked, field.demo.demo_id),
            view_index=view_index,
            demo_id=field.demo.demo_id,
            similarity=field.similarity,
            timings_s=timings,
            skipped_views=skipped,
        )

    # ---- steps -----------------------------------------------------------------------
    def _perceive_view(
        self, request: GraspRequest, index: int, skipped: list[str]
    ) -> PerceiveReply | None:
        """Perception on view `index`; None (and a note in `skipped`) if not found there."""
        try:
            reply = self._call(
                "perception",
                "perceive",
                PerceiveRequest(
                    observation=request.observations[index],
                    prompt=request.prompt,
                    voxel_m=CLOUD_VOXEL_M,
                ),
            )
        except NotFoundError as error:
            skipped.append(f"view {index}: {error.message}")
            return None
        assert isinstance(reply, PerceiveReply)
        found, needed = len(reply.cloud.points_world), self.config.sampler.min_points
        if found < needed:
            # Too little of the object to grasp from this view: take the next one.
            skipped.append(
                f"view {index}: the object's cloud has {found} points, fewer than the "
                f"{needed} grasping needs"
            )
            return None
        return reply

    def _perceive(
        self, request: GraspRequest, timings: dict[str, float]
    ) -> tuple[PerceiveReply, int, list[str]]:
        """The first view, in order, that shows the prompted object."""
        skipped: list[str] = []
        t0 = time.perf_counter()
        for index in range(len(request.observations)):
            t_view = time.perf_counter()
            reply = self._perceive_view(request, index, skipped)
            if reply is not None:
                now = time.perf_counter()
                timings["perception_call"] = now - t0  # every view tried
                timings["perception"] = reply.timings_s.get("total", now - t_view)
                # The call that found it, beyond perception's own time: on the wire.
                timings["perception_transport"] = max(0.0, now - t_view - timings["perception"])
                return reply, index, skipped
        raise NotFoundError(
            f"perception found {request.prompt!r} in none of the {len(request.observations)} views",
            details={"views": skipped},
        )

    def _perceive_rest(
        self, request: GraspRequest, first: int, skipped: list[str]
    ) -> list[ObjectCloud]:
        """The object in every view after `first` that shows it (multi-view test)."""
        replies = [
            self._perceive_view(request, index, skipped)
            for index in range(first + 1, len(request.observations))
        ]
        return [reply.cloud for reply in replies if reply is not None]

    def _call(self, service: str, verb: str, message):  # type: ignore[no-untyped-def]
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

    def _collision_on(self, requested: bool | None) -> bool:
        """A request's `collision`, or the planner's setting where it has none."""
        return self.config.use_collision if requested is None else requested

    def _optimize(  # type: ignore[no-untyped-def]
        self,
        demo_field,
        demo_grasp,
        test_field,
        primitive,
        num_grasps,
        seed,
        table_z,
        collision=None,
        scene_points=None,
    ):
        if demo_field.dim != test_field.dim:
            raise BadRequestError(
                f"the demo field has feature dimension {demo_field.dim} but the test field "
                f"{test_field.dim}: both must come from the same vision-language backend"
            )
        if demo_grasp.primitive != primitive:
            raise BadRequestError(
                f"the demo grasp is a {demo_grasp.primitive} grasp, not {primitive}"
            )
        demo = DemoGrasp(
            T_world_palm=demo_grasp.T_world_palm,
            joints=demo_grasp.joints_target_rad,
            primitive=demo_grasp.primitive,
            demo_id=demo_grasp.demo_id,
        )
        return plan_grasps(
            demo_field,
            demo,
            test_field,
            primitive,
            num_grasps,
            replace(
                self.config,
                seed=seed,
                use_collision=self._collision_on(collision),
            ),
            table_z=table_z,
            scene_points=scene_points,
        )


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(PlannerService, argv)


if __name__ == "__main__":
    sys.exit(main())
