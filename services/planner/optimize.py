"""The primitive-based grasp optimisation loop (paper Sec. III-D; docs/method.md).

The reduced grasp g_p of each initial grasp, palm rotation (6D, Zhou et al.) + palm
translation + the primitive's command c (joints = clamp(offset + M c)), is optimised, all
initial grasps together as one batch, to minimise E (`lensdff.planner.energy`: E_feat,
E_norm, E_coll) at the hand points `lensdff.planner.hand_points` gives. Adam on all
parameters; after each step the command is projected back into [0, 1] (so the joints stay
within the primitive's range, itself within the hand's limits). Neighbours on the test
field (and the nearest scene points) are searched every `refresh_every` iterations
(`lensdff.shared.grasping.features`) and held in the loop's state between searches.

Each result's target joints are the optimised joints pushed `contact_push_rad` further
in the primitive's closing direction (`pushed_target`), as the paper's impedance
controller presses past the contact; its pre-shape is the primitive's open shape, or for
the primitives in `preshape_open_primitives` the optimised joints opened
`preshape_open_rad` (`opened_preshape`; docs/experiments/2026-12-13-preshape.md). Results come
back ordered by final energy (`lensdff.planner.ranking`).

Successive halving (ours, `halving_rungs`): after each rung's iteration the batch keeps
its better `halving_keep` share, ordered as the results are ranked (approach rule, then
energy), never fewer than the caller's `survivors`; the kept grasps go on with their
Adam moments and neighbours, so a cut changes which grasps are optimised, not how.

Device: the loop's tensors live on `config.device` (cpu, cuda, cuda:N); the KD-tree
neighbour searches run on the host every `refresh_every` iterations and send their
indices to the device.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
from lensdff.planner.config import DEFAULT_CONFIG, PlannerConfig
from lensdff.planner.energy import (
    DenseNeighbours,
    RankOneEnergy,
    collision_energy,
    nearest_scene_points,
    normal_energy,
    total_energy,
)
from lensdff.planner.hand_points import HandPoints, opened_preshape, pushed_target
from lensdff.planner.ranking import energy_ranked
from lensdff.planner.sampler import SampledGrasps, check_primitive, sample_grasps
from lensdff.shared.deadline import check_deadline
from lensdff.shared.errors import BadRequestError
from lensdff.shared.grasping.features import (
    FeatureField,
    FieldReader,
    neighbour_planes,
    weighted_scalars_planes,
)
from lensdff.shared.hand.grasp import matrix_from_rotation_6d, rotation_6d_from_matrix
from lensdff.shared.hand.primitives import joints_from_command
from lensdff.shared.messages import Grasp, Primitive
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoGrasp:
    """The demonstrated grasp on the demo field (world frame of the demo cloud)."""

    T_world_palm: np.ndarray  # (4, 4)
    joints: np.ndarray  # (15,) rad
    primitive: str
    demo_id: str | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.T_world_palm, dtype=np.float64)
        joints = np.asarray(self.joints, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise BadRequestError(f"demo T_world_palm must be a finite (4, 4), got {T.shape}")
        if joints.shape != (15,) or not np.all(np.isfinite(joints)):
            raise BadRequestError(f"demo joints must be finite (15,), got {joints.shape}")
        check_primitive(self.primitive)
        object.__setattr__(self, "T_world_palm", T)
        object.__setattr__(self, "joints", joints)


@dataclass(frozen=True)
class PlannedGrasp:
    """One ranked grasp. Energies are None for sampler-only grasps."""

    primitive: Primitive
    T_world_palm: np.ndarray  # (4, 4) float64, palm grasp frame in world
    joints_pre: np.ndarray  # (15,) rad, the pre-shape the hand opens to first
    joints: np.ndarray  # (15,) rad, the optimised (contact) joints
    joints_target: np.ndarray  # (15,) rad, closing target: `joints` pushed past contact
    command: np.ndarray  # (k,) the primitive command of `joints`
    energy: float | None = None
    e_feat: float | None = None
    e_norm: float | None = None
    e_collision: float | None = None
    demo_id: str | None = None

    def to_message(self) -> Grasp:
        return Grasp(
            primitive=self.primitive,
            T_world_palm=self.T_world_palm,
            joints_pre_rad=self.joints_pre,
            joints_target_rad=self.joints_target,
            energy=self.energy,
            demo_id=self.demo_id,
        )


def _check_inputs(
    demo_field: FeatureField, test_field: FeatureField, demo: DemoGrasp, primitive: str
) -> Primitive:
    """The checked primitive, or BadRequestError naming what does not fit."""
    checked = check_primitive(primitive)
    for name, value in (("demo_field", demo_field), ("test_field", test_field)):
        if not isinstance(value, FeatureField):
            raise BadRequestError(f"{name} must be a FeatureField, got {type(value).__name__}")
    if not isinstance(demo, DemoGrasp):
        raise BadRequestError(f"demo_grasp must be a DemoGrasp, got {type(demo).__name__}")
    if demo_field.dim != test_field.dim:
        raise BadRequestError(
            f"the demo field's features have D={demo_field.dim} but the test field's "
            f"D={test_field.dim}; both must come from the same feature model"
        )
    if demo.primitive != primitive:
        raise BadRequestError(
            f"the demo grasp is a {demo.primitive!r} grasp but {primitive!r} was asked for"
        )
    return checked


@dataclass(frozen=True)
class Objective:
    """What E reads that stays fixed during the loop: the hand points, the test field,
    the demo's side of E_feat, the initial palm axes, the table and the scene."""

    config: PlannerConfig
    primitive: Primitive
    hand: HandPoints  # the feature points (E_feat)
    test: FieldReader
    rank_one: bool
    rank_one_energy: RankOneEnergy | None  # rank-one fields: E_feat on scalars
    demo_features: torch.Tensor | None  # (M, D) otherwise: the demo's features at the hand
    initial_x: torch.Tensor  # (B, 3) world, the normal-based palm x-axes (E_norm)
    table_z: float | None
    # With the collision penalty: the whole hand (E_coll), in both shapes, and where the
    # feature points are among its points; the scene points and their KD-tree.
    whole_hand: HandPoints | None
    feature_of_whole: torch.Tensor | None  # (M,) int64
    scene_points: torch.Tensor | None  # (S, 3) float32 world
    scene_tree: cKDTree | None


@dataclass(frozen=True)
class FeatureNeighbours:
    """Each hand point's k neighbours on the test field, from one neighbour search."""

    index: torch.Tensor  # (B, M, k) int64 into the test field's points
    points: torch.Tensor  # (B, M, k, 3) world
    scalars: torch.Tensor | None = None  # (B, M, k), rank-one fields
    planes: torch.Tensor | None = None  # `neighbour_planes` of `points`, rank-one fields
    dense: DenseNeighbours | None = None  # raw features

    def select(self, keep: torch.Tensor) -> FeatureNeighbours:
        """The neighbours of the grasps `keep` (n,) int64 indices into the batch."""
        dense = self.dense
        if dense is not None:
            dense = DenseNeighbours(dense.gram[keep], dense.cross[keep], dense.demo_square)
        return FeatureNeighbours(
            self.index[keep],
            self.points[keep],
            scalars=None if self.scalars is None else self.scalars[keep],
            planes=None if self.planes is None else self.planes[:, keep],
            dense=dense,
        )


@dataclass
class LoopState:
    """The optimised parameters of the batch and what the last neighbour search found."""

    translation: torch.Tensor  # (B, 3), palm translation / translation_scale_m
    rotation_6d: torch.Tensor  # (B, 6), palm rotation
    command: torch.Tensor  # (B, k) in [0, 1], the primitive command
    neighbours: FeatureNeighbours | None = None
    scene_nearest: torch.Tensor | None = None  # (B, 3, 2 H) world, per search

    def parameters(self) -> list[torch.Tensor]:
        return [self.translation, self.rotation_6d, self.command]


def prepare(
    demo_field: FeatureField,
    demo: DemoGrasp,
    test_field: FeatureField,
    primitive: Primitive,
    initial: SampledGrasps,
    config: PlannerConfig,
    table_z: float | None,
    scene_points: np.ndarray | None,
) -> tuple[Objective, LoopState]:
    """The fixed part of E and the loop's starting state, the initial grasps, on
    `config.device`."""
    device = torch.device(config.device)
    hand = HandPoints(config, primitive)
    test = FieldReader(test_field, config.features, device=device)
    rank_one = demo_field.rank_one and test_field.rank_one
    demo_reader = FieldReader(demo_field, config.features)
    rank_one_energy = demo_features = None
    with torch.no_grad():
        # The demo's own joints, not a command's: exact FK (on the host, once).
        demo_points = hand.world_fk(
            torch.as_tensor(demo.joints[None], dtype=torch.float32),
            torch.as_tensor(demo.T_world_palm[None], dtype=torch.float32),
        )
        if rank_one:
            rank_one_energy = RankOneEnergy(
                demo_reader.scalars(demo_points)[0].to(device),  # a (M,)
                torch.as_tensor(demo_field.direction, device=device),
                torch.as_tensor(test_field.direction, device=device),
            )
        else:
            demo_features = demo_reader.features(demo_points)[0].to(device)  # (M, D)
    hand.to(device)

    T0 = torch.as_tensor(initial.T_world_palm, dtype=torch.float32, device=device)
    initial_x = T0[:, :3, 0].clone()
    scale = config.translation_scale_m
    command = torch.as_tensor(initial.command, dtype=torch.float32, device=device)
    state = LoopState(
        translation=(T0[:, :3, 3] / scale).clone().requires_grad_(True),
        rotation_6d=rotation_6d_from_matrix(T0[:, :3, :3]).clone().requires_grad_(True),
        command=command.clone().requires_grad_(True),
    )
    whole_hand = feature_of_whole = None
    if config.use_collision:
        # The table penalty reads the whole hand, not only the feature points.
        whole_hand = HandPoints(replace(config, inner_side_only=False), primitive)
        # The feature points are a subset of the whole hand's, posed the same way: pose
        # the whole hand once per step and pick them out.
        position = {int(i): k for k, i in enumerate(whole_hand.point_ids)}
        feature_of_whole = torch.tensor([position[int(i)] for i in hand.point_ids], device=device)
        whole_hand.set_preshape(config.preshape_open_rad_of(primitive))
        whole_hand.to(device)
    scene_t = scene_tree = None
    if scene_points is not None and len(scene_points) > 0:
        scene_t = torch.as_tensor(np.asarray(scene_points, dtype=np.float32), device=device)
        scene_tree = cKDTree(np.asarray(scene_points, dtype=np.float64))
    objective = Objective(
        config=config,
        primitive=primitive,
        hand=hand,
        test=test,
        rank_one=rank_one,
        rank_one_energy=rank_one_energy,
        demo_features=demo_features,
        initial_x=initial_x,
        table_z=table_z,
        whole_hand=whole_hand,
        feature_of_whole=feature_of_whole,
        scene_points=scene_t,
        scene_tree=scene_tree,
    )
    return objective, state


# observer(iteration, objective, state), called before each iteration of the loop and
# once after the last.
Observer = Callable[[int, Objective, LoopState], None]


def palm_pose(state: LoopState, translation_scale_m: float) -> torch.Tensor:
    """-> T_world_palm (B, 4, 4) of the state's rotation and translation."""
    rotation = matrix_from_rotation_6d(state.rotation_6d)
    translation = state.translation * translation_scale_m
    top = torch.cat([rotation, translation[..., None]], dim=-1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], device=top.device).expand(len(top), 1, 4)
    return torch.cat([top, bottom], 1)


def search_neighbours(objective: Objective, points_planes: torch.Tensor) -> FeatureNeighbours:
    """The test field's neighbours of the hand points (B, 3, M) world, and what E_feat
    reads of them until the next search."""
    test = objective.test
    index = test.neighbours(points_planes.transpose(1, 2))
    points = test.gather_points(index)
    if objective.rank_one:
        return FeatureNeighbours(
            index, points, scalars=test.gather_scalars(index), planes=neighbour_planes(points)
        )
    assert objective.demo_features is not None
    features = test.feature_values.index_select(0, index.reshape(-1))
    dense = DenseNeighbours.of(features.reshape(*index.shape, -1), objective.demo_features)
    return FeatureNeighbours(index, points, dense=dense)


def energy_terms(objective: Objective, state: LoopState, refresh: bool) -> dict[str, torch.Tensor]:
    """The batch's energies (B,) each: energy, e_feat, e_norm, e_collision; neighbours
    searched again (into `state`) when `refresh`."""
    config = objective.config
    T_world_palm = palm_pose(state, config.translation_scale_m)
    # The joints are needed in the loop only where the points come from the FK.
    hand = objective.hand
    joints = joints_from_command(objective.primitive, state.command) if hand.needs_joints else None
    whole = None
    if objective.whole_hand is not None:
        # The whole hand as optimised and in its pre-shape, posed together.
        base = torch.cat(
            [
                objective.whole_hand.base_planes(state.command, joints),
                objective.whole_hand.preshape_base_planes(state.command, joints),
            ],
            dim=2,
        )
        whole = objective.whole_hand.planes_to_world(base, T_world_palm)  # (B, 3, 2 H)
        assert objective.feature_of_whole is not None
        points = whole.index_select(2, objective.feature_of_whole)  # (B, 3, M)
    else:
        points = hand.planes_to_world(hand.base_planes(state.command, joints), T_world_palm)
    if refresh or state.neighbours is None:
        state.neighbours = search_neighbours(objective, points)
    neighbours = state.neighbours
    if objective.rank_one:
        assert objective.rank_one_energy is not None
        assert neighbours.planes is not None and neighbours.scalars is not None
        test_scalars = weighted_scalars_planes(
            points.transpose(0, 1), neighbours.planes, neighbours.scalars, config.features
        )
        e_feat = objective.rank_one_energy(test_scalars)
    else:
        assert neighbours.dense is not None
        weights = objective.test.weights(points.transpose(1, 2), neighbours.points)
        e_feat = neighbours.dense.energy(weights)
    e_norm = normal_energy(T_world_palm, objective.initial_x)
    e_collision = None
    if whole is not None:
        if objective.scene_tree is not None and (refresh or state.scene_nearest is None):
            assert objective.scene_points is not None
            state.scene_nearest = nearest_scene_points(
                whole,
                objective.scene_tree,
                objective.scene_points,
                4.0 * config.collision_margin_m,
                config.features.search_workers,
            )
        e_collision = collision_energy(
            whole,
            objective.table_z,
            state.scene_nearest if objective.scene_tree is not None else None,
            config.collision_margin_m,
            config.collision_scale_m,
        )
    energy = total_energy(e_feat, e_norm, e_collision, config.lambda_norm, config.collision_weight)
    if e_collision is None:
        e_collision = torch.zeros_like(e_feat)
    return {"energy": energy, "e_feat": e_feat, "e_norm": e_norm, "e_collision": e_collision}


def initial_grasps(
    test_field: FeatureField, primitive: Primitive, config: PlannerConfig, table_z: float | None
) -> SampledGrasps:
    """The normal-based initial grasps of the test cloud: `config.n_init` of them, drawn
    with the planner's seed and sampler settings (`sampler.sample_grasps`)."""
    return sample_grasps(
        test_field.points,
        test_field.normals,
        primitive,
        config.n_init,
        rng=config.seed,
        config=config.sampler,
        table_z=table_z,
    )


def optimize(
    demo_field: FeatureField,
    demo_grasp: DemoGrasp,
    test_field: FeatureField,
    primitive: str,
    config: PlannerConfig = DEFAULT_CONFIG,
    table_z: float | None = None,
    scene_points: np.ndarray | None = None,
    initial: SampledGrasps | None = None,
    survivors: int | None = None,
    observer: Observer | None = None,
) -> list[PlannedGrasp]:
    """Optimise `config.n_init` normal-based initial grasps on the test field toward the
    demo grasp's features; returns the grasps that ran to the end ranked by final
    energy, lowest first: all of them, or with `survivors` set, what successive halving
    (`config.halving_rungs`) left, never fewer than `survivors`. observer: called with
    (iteration, objective, state) before each iteration and once after the last
    (iteration = config.iterations), for measurements (benchmarks/halving.py).

    demo_field, test_field: `FeatureField`s of the same feature dimension (rank-one form for
    the scalar path); table_z: world z of the table top (world z up) for the sampler's check
    and the collision penalty; scene_points: (S, 3) world points of *other* objects, for the
    collision penalty; initial: grasps to start from instead of sampling (for tests and
    comparisons). BadRequestError for mismatched fields, an unknown primitive or a demo
    grasp of another primitive.
    """
    primitive = _check_inputs(demo_field, test_field, demo_grasp, primitive)
    if initial is None:
        initial = initial_grasps(test_field, primitive, config, table_z)
    elif initial.primitive != primitive:
        raise BadRequestError(f"initial grasps are {initial.primitive!r}, not {primitive!r}")
    if survivors is not None and survivors < 1:
        raise BadRequestError(f"survivors must be at least 1, got {survivors}")
    objective, state = prepare(
        demo_field, demo_grasp, test_field, primitive, initial, config, table_z, scene_points
    )
    return _run(objective, state, demo_grasp.demo_id, survivors, observer)


def _adam(parameters: list[torch.Tensor], lr: float) -> torch.optim.Adam:
    # fused: one kernel for all parameters' updates (the same Adam, faster).
    # Chosen by measurement: docs/experiments/2026-12-18-planner-loop-speed.md.
    return torch.optim.Adam(parameters, lr=lr, fused=True)


def cut_survivors(objective: Objective, state: LoopState, survivors: int) -> torch.Tensor | None:
    """(n,) int64 batch indices of the grasps a halving cut keeps, in batch order: the
    first `max(survivors, ceil(halving_keep * B))` in the results' order (approach rule,
    then energy, at the current parameters); None when that is the whole batch."""
    size = len(state.command)
    keep = max(survivors, math.ceil(objective.config.halving_keep * size))
    if keep >= size:
        return None
    order = torch.argsort(cut_key(objective, state), stable=True)
    return torch.sort(order[:keep]).values


def cut_key(objective: Objective, state: LoopState) -> torch.Tensor:
    """(B,) float64, what a halving cut orders the batch by, lowest first: the energy at
    the current parameters, the grasps whose approach rises past `max_approach_rise`
    after all others (`ranking.approach_ranked`)."""
    with torch.no_grad():
        energy = energy_terms(objective, state, refresh=False)["energy"].double()
        rise = matrix_from_rotation_6d(state.rotation_6d)[:, 2, 0]
        return energy + torch.where(rise > objective.config.max_approach_rise, 1e12, 0.0).double()


def select(
    objective: Objective, state: LoopState, optimiser: torch.optim.Adam, keep: torch.Tensor
) -> tuple[Objective, LoopState, torch.optim.Adam]:
    """The loop narrowed to the grasps `keep` (n,) int64: their parameters, what the last
    neighbour searches found for them and their Adam moments and step count carried
    over, so that each goes on exactly as it would have in the whole batch."""
    old = state.parameters()
    translation, rotation_6d, command = (p.detach()[keep].clone().requires_grad_(True) for p in old)
    state = LoopState(
        translation,
        rotation_6d,
        command,
        neighbours=None if state.neighbours is None else state.neighbours.select(keep),
        scene_nearest=None if state.scene_nearest is None else state.scene_nearest[keep],
    )
    narrowed = _adam(state.parameters(), objective.config.lr)
    for before, after in zip(old, state.parameters(), strict=True):
        moments = optimiser.state.get(before)
        if moments:
            narrowed.state[after] = {
                "step": moments["step"].clone(),
                "exp_avg": moments["exp_avg"][keep].clone(),
                "exp_avg_sq": moments["exp_avg_sq"][keep].clone(),
            }
    return replace(objective, initial_x=objective.initial_x[keep]), state, narrowed


def _run(
    objective: Objective,
    state: LoopState,
    demo_id: str | None,
    survivors: int | None,
    observer: Observer | None = None,
) -> list[PlannedGrasp]:
    config = objective.config
    optimiser = _adam(state.parameters(), config.lr)
    refresh_every = config.features.refresh_every
    rungs = set(config.halving_rungs) if survivors is not None else set()
    for iteration in range(config.iterations):
        # The request's deadline (the caller's timeout): a typed timeout frees the worker.
        check_deadline("optimising grasps")
        if observer is not None:
            observer(iteration, objective, state)
        if iteration in rungs:
            assert survivors is not None
            keep = cut_survivors(objective, state, survivors)
            if keep is not None:
                objective, state, optimiser = select(objective, state, optimiser, keep)
        energy = energy_terms(objective, state, refresh=iteration % refresh_every == 0)["energy"]
        optimiser.zero_grad(set_to_none=True)
        energy.sum().backward()
        optimiser.step()
        with torch.no_grad():  # the projection onto the command's range
            state.command.clamp_(0.0, 1.0)
    if observer is not None:
        observer(config.iterations, objective, state)
    with torch.no_grad():
        final = energy_terms(objective, state, refresh=True)
        joints = joints_from_command(objective.primitive, state.command)
        T_world_palm = palm_pose(state, config.translation_scale_m)
    logger.debug("optimised %d grasps: energies %s", len(joints), final["energy"].tolist())
    return energy_ranked(
        _planned(objective, state, joints.cpu().numpy(), T_world_palm.cpu().numpy(), final, demo_id)
    )


def _planned(
    objective: Objective,
    state: LoopState,
    joints: np.ndarray,
    T_world_palm: np.ndarray,
    energies: dict[str, torch.Tensor],
    demo_id: str | None,
) -> list[PlannedGrasp]:
    """The batch as planned grasps, in batch order."""
    primitive, config = objective.primitive, objective.config
    joints = joints.astype(np.float64)  # (n, 15)
    pre = opened_preshape(primitive, joints, config.preshape_open_rad_of(primitive))
    target = pushed_target(primitive, joints, config.contact_push_rad)
    command = state.command.detach().cpu().numpy().astype(np.float64)
    values = {name: tensor.cpu().numpy().astype(np.float64) for name, tensor in energies.items()}
    return [
        PlannedGrasp(
            primitive=primitive,
            T_world_palm=_rigid(T_world_palm[i]),
            joints_pre=pre[i],
            joints=joints[i],
            joints_target=target[i],
            command=command[i],
            energy=float(values["energy"][i]),
            e_feat=float(values["e_feat"][i]),
            e_norm=float(values["e_norm"][i]),
            e_collision=float(values["e_collision"][i]),
            demo_id=demo_id,
        )
        for i in range(len(joints))
    ]


def _rigid(T: np.ndarray) -> np.ndarray:
    """(4, 4) float32 pose -> float64 with its rotation re-orthonormalised (float drift)."""
    T = np.asarray(T, dtype=np.float64).copy()
    u, _, vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = u @ vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T
