"""Demos from simulation, the stand-in for teleoperation (`lensdff demo record`).

Render the demo views of an object, perceive it in each view, then search grasps of the
primitive with the normal-based sampler (planner `sample`), keep those that the evaluator
holds for 3 s without pre-grasp penetration, and store the most robust of them in distill
(`demos/add`): each candidate is run again moved by a few millimetres and tilted by a few
degrees (`RecordSettings.robust_trials`), and the one that holds most often wins, as a
teleoperator would show a firm grasp rather than one that barely holds.

Where to search: on the perceived demo cloud, unless the prompt names a part of the object
("the handle of a mug", a part caption of the object library). Then the grasps are
sampled on that part's surface, from the object's model at its pose in the scene, as a
teleoperator asked for the handle grasps the handle: sampled on the whole cloud, a
handle-prompted demo almost never touches the handle (docs/benchmark.md, "Demos of a
named part"). Only the expert's search uses the model; the demo's views and clouds are
perceived as a user's would be.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from lensdff.shared.client import Client
from lensdff.shared.errors import NotFoundError
from lensdff.shared.messages import (
    CLOUD_VOXEL_M,
    DemoAddReply,
    DemoAddRequest,
    DemoSummary,
    EvaluateReply,
    EvaluateRequest,
    Grasp,
    GraspReply,
    ObjectCloud,
    Observation,
    ObserveReply,
    ObserveRequest,
    PerceiveReply,
    PerceiveRequest,
    SampleRequest,
    Scene,
    SceneReply,
    SceneRequest,
)
from lensdff.shared.sim.objects.library import ObjectLibrary, default_library, normalise_name
from lensdff.shared.sim.scene import scene_object
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

HOLD_BUCKET = "3"  # a demo grasp must hold longer than 3 s, as the benchmark's success


@dataclass(frozen=True)
class RecordSettings:
    grasps_per_round: int = 16  # sampled and evaluated together
    max_rounds: int = 6  # give up after this many rounds without a holding grasp
    # Each view's cloud is downsampled in perception to this voxel edge: a full-resolution
    # view has ~20k points x 384 features, 4 views would be a ~75 MB demo.
    view_voxel_m: float = CLOUD_VOXEL_M
    timeout_s: float = 120.0
    # Robust choice among the holding grasps of a round: each is re-run this many times,
    # its palm moved up to `robust_shift_m` and tilted up to `robust_tilt_rad` (uniform,
    # seeded); 0 keeps the first grasp that held.
    robust_trials: int = 8
    robust_candidates: int = 4  # at most this many held grasps of a round are compared
    robust_shift_m: float = 0.005
    robust_tilt_rad: float = 0.05
    part_points: int = 1500  # surface points sampled on a prompted part


class NoHoldingGraspError(NotFoundError):
    """The sampler found no grasp that held; try another primitive, object or more rounds."""


def scene_of(
    client: Client, seed: int, objects: list[str] | None, timeout_s: float = 60.0
) -> Scene:
    """The evaluator's scene for `seed` with `objects` (None: three random objects)."""
    request = (
        SceneRequest(seed=seed, objects=objects, n_objects=len(objects))
        if objects
        else SceneRequest(seed=seed)
    )
    reply = client.request(
        "evaluator",
        "scene",
        request,
        timeout_s=timeout_s,
    )
    assert isinstance(reply, SceneReply)
    return reply.scene


def perceive_each(
    client: Client,
    observations: list[Observation],
    prompt: str,
    *,
    timeout_s: float = 60.0,
    voxel_m: float | None = RecordSettings.view_voxel_m,
    report: Callable[[int, PerceiveReply | None, str], None] | None = None,
) -> list[PerceiveReply]:
    """Each view perceived with `prompt`; views where it is not found are skipped (and
    reported); NotFoundError when it is in none of them."""
    perceived = []
    for index, view in enumerate(observations):
        try:
            reply = client.request(
                "perception",
                "perceive",
                PerceiveRequest(observation=view, prompt=prompt, voxel_m=voxel_m),
                timeout_s=timeout_s,
            )
        except NotFoundError as error:
            if report is not None:
                report(index, None, error.message)
            continue
        assert isinstance(reply, PerceiveReply)
        if report is not None:
            report(index, reply, "")
        perceived.append(reply)
    if not perceived:
        raise NotFoundError(f"perception found {prompt!r} in none of the {len(observations)} views")
    return perceived


def perceive_views(
    client: Client,
    scene: Scene,
    target: str,
    prompt: str,
    timeout_s: float = 60.0,
    voxel_m: float | None = RecordSettings.view_voxel_m,
) -> list[PerceiveReply]:
    """The demo views of `target`, each perceived with `prompt`; views without it skipped."""
    observed = client.request(
        "evaluator",
        "observe",
        ObserveRequest(scene=scene, view_set="demo", target=target),
        timeout_s=timeout_s,
    )
    assert isinstance(observed, ObserveReply)

    def warn(index: int, reply: PerceiveReply | None, problem: str) -> None:
        if reply is None:
            log.warning("demo view %d of %s: %s", index, target, problem)

    return perceive_each(
        client, observed.observations, prompt, timeout_s=timeout_s, voxel_m=voxel_m, report=warn
    )


def _fused_points(clouds: list[ObjectCloud]) -> tuple[np.ndarray, np.ndarray]:
    points = np.concatenate([c.points_world for c in clouds]).astype(np.float32)
    normals = np.concatenate([c.normals_world for c in clouds]).astype(np.float32)
    return points, normals


def named_part_surface(
    scene: Scene,
    object_name: str,
    prompt: str,
    count: int = RecordSettings.part_points,
    *,
    seed: int = 0,
    library: ObjectLibrary | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Where the simulated expert grasps when `prompt` is the caption of one of the
    object's parts ("the handle of a mug"): about `count` points_world (P, 3) float32 on
    that part's outer surface in the scene, with outward unit normals_world (P, 3)
    float32; None when the prompt names no part. Points inside another convex piece of
    the object (where handle and body meet) are left out."""
    library = library or default_library()
    item = scene_object(scene, object_name, library)
    model = library.build(item.category, item.seed)
    wanted = normalise_name(prompt.strip().rstrip("."))
    part = next((p for p in model.parts if normalise_name(p.caption) == wanted), None)
    if part is None:
        return None
    rng = np.random.default_rng(seed)
    areas = np.array([piece.area for piece in part.pieces])
    counts = rng.multinomial(count, areas / areas.sum())
    points, normals = [], []
    for piece, n in zip(part.pieces, counts, strict=True):
        faces = rng.choice(len(piece.faces), size=n, p=piece.area_faces / piece.area)
        a, b, c = np.moveaxis(piece.triangles[faces], 1, 0)  # each (n, 3): the corners
        u, v = rng.uniform(size=(2, n, 1))
        flip = (u + v) > 1.0  # fold the far half of the unit square back into the triangle
        u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
        points.append(a + u * (b - a) + v * (c - a))
        normals.append(piece.face_normals[faces])
    points_object, normals_object = np.concatenate(points), np.concatenate(normals)
    outside = np.ones(len(points_object), dtype=bool)
    for _, piece in model.pieces():
        # Convex piece: a point is inside iff it lies behind every face plane (by a hair).
        offsets = points_object[:, None, :] - piece.triangles[None, :, 0]  # (P, F, 3)
        depth = np.einsum("pfk,fk->pf", offsets, piece.face_normals)
        outside &= ~np.all(depth < -1e-4, axis=1)
    T = np.asarray(item.T_world_object, dtype=np.float64)
    points_world = points_object[outside] @ T[:3, :3].T + T[:3, 3]
    normals_world = normals_object[outside] @ T[:3, :3].T
    return points_world.astype(np.float32), normals_world.astype(np.float32)


def record_demo(
    client: Client,
    scene: Scene,
    object_name: str,
    primitive: str,
    prompt: str,
    *,
    settings: RecordSettings = RecordSettings(),
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> DemoSummary:
    """Perceive, search a holding grasp, store: the new demo's summary."""
    perceived = perceive_views(
        client, scene, object_name, prompt, settings.timeout_s, settings.view_voxel_m
    )
    clouds = [p.cloud for p in perceived]
    points, normals = _fused_points(clouds)
    part = named_part_surface(scene, object_name, prompt, settings.part_points, seed=seed)
    if part is not None:
        points, normals = part
        log.info("%s/%s: grasps searched on the part %r names", object_name, primitive, prompt)
    table_z = float(scene.table_height_m)
    for round_index in range(settings.max_rounds):
        sampled = client.request(
            "planner",
            "sample",
            SampleRequest(
                primitive=primitive,  # type: ignore[arg-type]
                points_world=points,
                normals_world=normals,
                num_grasps=settings.grasps_per_round,
                seed=seed * 1000 + round_index,
                table_z_m=table_z,
            ),
            timeout_s=settings.timeout_s,
        )
        assert isinstance(sampled, GraspReply)
        evaluated = client.request(
            "evaluator",
            "evaluate",
            EvaluateRequest(scene=scene, target=object_name, grasps=sampled.grasps),
            timeout_s=settings.timeout_s,
        )
        assert isinstance(evaluated, EvaluateReply)
        held = [
            i
            for i, result in enumerate(evaluated.results)
            if result.held_over_s.get(HOLD_BUCKET) and not result.pregrasp_penetration
        ]
        if progress is not None:
            progress(
                f"{object_name}/{primitive}: round {round_index + 1}, "
                f"{len(held)}/{len(evaluated.results)} held"
            )
        if held:
            best = _most_robust(
                client,
                scene,
                object_name,
                sampled.grasps,
                held,
                settings,
                seed * 1000 + round_index,
            )
            chosen = sampled.grasps[best]
            contact = evaluated.results[best].joints_at_contact_rad
            # The demo grasp is the hand as it held the object: the joints where the
            # fingers stopped, not the closing target pushed past contact.
            grasp = chosen.model_copy(
                update={
                    "joints_target_rad": contact
                    if contact is not None
                    else chosen.joints_target_rad
                }
            )
            added = client.request(
                "distill",
                "demos/add",
                DemoAddRequest(
                    object_name=object_name,
                    prompt=prompt,
                    primitive=primitive,  # type: ignore[arg-type]
                    backend=perceived[0].backend,
                    language_feature=perceived[0].language_feature,
                    views=clouds,
                    grasp=grasp,
                ),
                timeout_s=settings.timeout_s,
            )
            assert isinstance(added, DemoAddReply)
            return added.demo
    raise NoHoldingGraspError(
        f"no sampled {primitive} grasp of {object_name} held for 3 s in "
        f"{settings.max_rounds * settings.grasps_per_round} trials",
        details={"object": object_name, "primitive": primitive},
    )


def perturbed(
    T_world_palm: np.ndarray, shift_m: float, tilt_rad: float, rng: np.random.Generator
) -> np.ndarray:
    """`T_world_palm: (4, 4)` moved by a uniform random offset of at most `shift_m` and
    turned about the palm origin by a uniform random angle of at most `tilt_rad`."""
    direction = rng.normal(size=3)
    offset = direction / np.linalg.norm(direction) * shift_m * rng.uniform() ** (1 / 3)
    axis = rng.normal(size=3)
    turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * tilt_rad * rng.uniform())
    T = np.array(T_world_palm, dtype=np.float64)
    T[:3, :3] = turn.as_matrix() @ T[:3, :3]
    T[:3, 3] += offset
    return T


def _most_robust(
    client: Client,
    scene: Scene,
    object_name: str,
    grasps: list[Grasp],
    held: list[int],
    settings: RecordSettings,
    seed: int,
) -> int:
    """Of the held candidates `held` (indices into `grasps`), the one whose perturbed
    copies hold most often (ties: the first); `held[0]` when robustness is off."""
    held = held[: settings.robust_candidates]
    if settings.robust_trials <= 0 or len(held) == 1:
        return held[0]
    rng = np.random.default_rng(seed)
    trials = [
        grasps[i].model_copy(
            update={
                "T_world_palm": perturbed(
                    grasps[i].T_world_palm, settings.robust_shift_m, settings.robust_tilt_rad, rng
                )
            }
        )
        for i in held
        for _ in range(settings.robust_trials)
    ]
    evaluated = client.request(
        "evaluator",
        "evaluate",
        EvaluateRequest(scene=scene, target=object_name, grasps=trials),
        timeout_s=settings.timeout_s,
    )
    assert isinstance(evaluated, EvaluateReply)
    holds = [
        sum(
            bool(result.held_over_s.get(HOLD_BUCKET))
            for result in evaluated.results[
                k * settings.robust_trials : (k + 1) * settings.robust_trials
            ]
        )
        for k in range(len(held))
    ]
    log.info(
        "%s: robustness of the held grasps %s (of %d)", object_name, holds, settings.robust_trials
    )
    return held[int(np.argmax(holds))]
