"""What the planner's verbs do, without Zenoh: plan grasps on given fields, the sampler
baseline, and the robot's `grasp` (docs/method.md).

`grasp` runs perception on the first view that shows the prompted object (the next one
when perception does not find it, or finds fewer points of it than grasping needs),
distill for demo retrieval and alignment, then the optimisation (`plan_grasps`) on the
aligned fields, with the rest of that view as obstacles for the collision penalty. The
calls to perception and distill go through `call` (`Call`), which the service backs with
its Zenoh client and a test with a function.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from lensdff.planner.config import DEFAULT_CONFIG, PlannerConfig
from lensdff.planner.hand_points import pushed_target
from lensdff.planner.obstacles import obstacle_points
from lensdff.planner.optimize import DemoGrasp, PlannedGrasp, initial_grasps, optimize
from lensdff.planner.ranking import ranked
from lensdff.planner.sampler import check_primitive
from lensdff.shared import messages
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.grasping.features import FeatureField
from lensdff.shared.hand.primitives import primitive_mapping
from lensdff.shared.messages import (
    CLOUD_VOXEL_M,
    FieldReply,
    FieldRequest,
    GraspRequest,
    Message,
    ObjectCloud,
    PerceiveReply,
    PerceiveRequest,
)

# call(service, verb, request) -> the reply; raises the service's typed errors.
Call = Callable[[str, str, Message], Message]


# ---- planning on given fields --------------------------------------------------------
def plan_grasps(
    demo_field: FeatureField,
    demo_grasp: DemoGrasp,
    test_field: FeatureField,
    primitive: str,
    num_grasps: int,
    config: PlannerConfig = DEFAULT_CONFIG,
    table_z: float | None = None,
    scene_points: np.ndarray | None = None,
) -> list[PlannedGrasp]:
    """What the planner service returns for a request of `num_grasps`: that many times
    `config.initial_per_grasp` initial grasps optimised together (`optimize`), cut by
    successive halving to no fewer than `config.survivors_per_grasp` per grasp, in the
    order of `ranking.ranked`, the first `num_grasps`. scene_points: (S, 3) world points
    of other objects, for the collision penalty."""
    if num_grasps < 1:
        raise BadRequestError(f"num_grasps must be at least 1, got {num_grasps}")
    n_init = num_grasps * config.initial_per_grasp
    planned = optimize(
        demo_field,
        demo_grasp,
        test_field,
        primitive,
        replace(config, n_init=n_init),
        table_z,
        scene_points=scene_points,
        survivors=num_grasps * config.survivors_per_grasp,
    )
    return ranked(planned, config, table_z)[:num_grasps]


def request_config(
    config: PlannerConfig, seed: int, collision: bool | None = None
) -> PlannerConfig:
    """The planner's config for one request: its seed, and its `collision` where it has
    one (None: the planner's setting)."""
    use_collision = config.use_collision if collision is None else collision
    return replace(config, seed=seed, use_collision=use_collision)


def sample_only(
    test_field: FeatureField,
    primitive: str,
    config: PlannerConfig = DEFAULT_CONFIG,
    table_z: float | None = None,
) -> list[PlannedGrasp]:
    """The paper's "grasp sampler" baseline: `config.n_init` normal-based grasps, not
    optimised. Target joints: the primitive's closed shape pushed past by
    `contact_push_rad` (the sampler knows no contact); pre-shape: the sampled joints."""
    if not isinstance(test_field, FeatureField):
        raise BadRequestError(f"test_field must be a FeatureField, got {type(test_field).__name__}")
    primitive = check_primitive(primitive)
    grasps = initial_grasps(test_field, primitive, config, table_z)
    closed = primitive_mapping(primitive).closed_joints
    target = pushed_target(primitive, closed, config.contact_push_rad)
    return [
        PlannedGrasp(
            primitive=primitive,
            T_world_palm=grasps.T_world_palm[i].copy(),
            joints_pre=grasps.joints[i].copy(),
            joints=grasps.joints[i].copy(),
            joints_target=target.copy(),
            command=grasps.command[i].copy(),
        )
        for i in range(len(grasps))
    ]


# ---- wire fields and grasps as the optimiser reads them --------------------------------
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
    """A featureless field on points (N, 3) world, normals (N, 3) or None (the sampler
    needs geometry only)."""
    n = len(points)
    return FeatureField(
        points=points,
        normals=normals,
        scalars=np.zeros(n, np.float32),
        direction=np.ones(1, np.float32),
    )


def demo_grasp_of(message: messages.Grasp) -> DemoGrasp:
    """A wire demo grasp -> the optimiser's (its target joints are the demo's joints)."""
    return DemoGrasp(
        T_world_palm=message.T_world_palm,
        joints=message.joints_target_rad,
        primitive=message.primitive,
        demo_id=message.demo_id,
    )


# ---- the robot's grasp -----------------------------------------------------------------
@dataclass(frozen=True)
class GraspPlan:
    """What `grasp` found: the ranked grasps and where they came from."""

    grasps: list[PlannedGrasp]
    view_index: int  # the observation the object was found in
    demo_id: str | None = None
    similarity: float | None = None  # Eq. 2's s of the demo and test prompts
    timings_s: dict[str, float] = field(default_factory=dict)
    skipped_views: list[str] = field(default_factory=list)  # why earlier views were passed


def grasp(request: GraspRequest, config: PlannerConfig, call: Call) -> GraspPlan:
    """The robot's grasp request: perception, distill, optimisation (module docstring),
    with the time of each stage (docs/wire-format.md, `grasp`)."""
    started = time.perf_counter()
    timings: dict[str, float] = {}
    min_points = config.sampler.min_points
    perceived, view_index, skipped = first_view(request, call, min_points, timings)
    clouds = [perceived.cloud]
    if request.fuse_views:
        t0 = time.perf_counter()
        clouds += other_views(request, view_index, skipped, call, min_points)
        timings["perception_extra_views"] = time.perf_counter() - t0
    if request.sampler_only:
        t0 = time.perf_counter()
        sampled = sample_only(
            cloud_field(perceived.cloud.points_world, perceived.cloud.normals_world),
            request.primitive,
            replace(config, n_init=request.num_grasps, seed=request.seed),
            table_z=request.table_z_m,
        )
        timings["sampling"] = time.perf_counter() - t0
        timings["transport"] = timings["perception_transport"]
        timings["total"] = time.perf_counter() - started
        return GraspPlan(sampled, view_index, timings_s=timings, skipped_views=skipped)
    t0 = time.perf_counter()
    reply = call(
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
    assert isinstance(reply, FieldReply)
    timings["distill_call"] = time.perf_counter() - t0
    timings.update({f"distill_{k}": v for k, v in reply.timings_s.items()})
    timings["distill_transport"] = max(
        0.0, timings["distill_call"] - reply.timings_s.get("total", timings["distill_call"])
    )
    timings["alignment"] = reply.timings_s.get("align", 0.0)
    t0 = time.perf_counter()
    planning = request_config(config, request.seed, request.collision)
    obstacles = None
    if planning.use_collision:
        # The rest of the view the target was found in: neighbours to keep clear of.
        obstacles = obstacle_points(
            request.observations[view_index], perceived.cloud.points_world, request.table_z_m
        )
        timings["obstacles"] = time.perf_counter() - t0
    planned = plan_grasps(
        field_of(reply.demo_field, "demo field"),
        demo_grasp_of(reply.demo_grasp),
        field_of(reply.test_field, "test field"),
        request.primitive,
        request.num_grasps,
        planning,
        table_z=request.table_z_m,
        scene_points=obstacles,
    )
    timings["optimisation"] = time.perf_counter() - t0
    timings["transport"] = timings["perception_transport"] + timings["distill_transport"]
    timings["total"] = time.perf_counter() - started
    return GraspPlan(
        planned,
        view_index,
        demo_id=reply.demo.demo_id,
        similarity=reply.similarity,
        timings_s=timings,
        skipped_views=skipped,
    )


def perceive_view(
    request: GraspRequest, index: int, skipped: list[str], call: Call, min_points: int
) -> PerceiveReply | None:
    """Perception on view `index`; None (and a note in `skipped`) if not found there or
    found with fewer than `min_points` points."""
    try:
        reply = call(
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
    found = len(reply.cloud.points_world)
    if found < min_points:
        # Too little of the object to grasp from this view: take the next one.
        skipped.append(
            f"view {index}: the object's cloud has {found} points, fewer than the "
            f"{min_points} grasping needs"
        )
        return None
    return reply


def first_view(
    request: GraspRequest, call: Call, min_points: int, timings: dict[str, float]
) -> tuple[PerceiveReply, int, list[str]]:
    """The first view, in order, that shows the prompted object: its perception reply,
    its index and why the views before it were skipped; the perception timings go into
    `timings`. NotFoundError naming every view if none does."""
    skipped: list[str] = []
    t0 = time.perf_counter()
    for index in range(len(request.observations)):
        t_view = time.perf_counter()
        reply = perceive_view(request, index, skipped, call, min_points)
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


def other_views(
    request: GraspRequest, first: int, skipped: list[str], call: Call, min_points: int
) -> list[ObjectCloud]:
    """The object in every view after `first` that shows it (multi-view test)."""
    replies = [
        perceive_view(request, index, skipped, call, min_points)
        for index in range(first + 1, len(request.observations))
    ]
    return [reply.cloud for reply in replies if reply is not None]
