"""Primitive-based grasp optimisation (paper Sec. III-D, "Primitive-based Grasp Optimization").

The reduced grasp g_p of each initial grasp, palm rotation (6D, Zhou et al.) + palm
translation + the primitive's command c (joints = clamp(offset + M c)), is optimised, all
initial grasps together as one batch, to minimise

    E = E_feat + lambda_norm * E_norm [+ collision_weight * E_coll]

- E_feat: the squared difference between the demo grasp's features on the demo field and
  the candidate's features on the test field, averaged over the hand points. With
  rank-one fields (features a_j u_d and b_j u_t) it is evaluated on scalars only:
  mean_j (a_j^2 |u_d|^2 + b_j^2 |u_t|^2 - 2 a_j b_j <u_d, u_t>); if either field has only
  raw features, on the D-dimensional features, expanded on the k neighbours' inner
  products once per neighbour search (`DenseNeighbours`).
- E_norm: 1 - cos of the angle between the palm's x-axis and its initial (normal-based)
  direction: the paper's "normal restriction".
- E_coll (ours, on by default, `use_collision`): points of the whole hand (back of the
  palm included), both as optimised and in the pre-shape the grasp will start from,
  below the table plane and within `collision_margin_m` of other scene points (what
  else the view shows, `lensdff.planner.obstacles`); squared depth in units of
  `collision_scale_m`, averaged over the points. With
  it on, grasps whose pre-shape still reaches below the table by more than
  `clearance_tolerance_m` are ranked after the others (`clearance_ranked`).

Adam on all parameters; after each step the command is projected back into [0, 1] (so the
joints stay within the primitive's range, itself within the hand's limits). Neighbours
are searched every `refresh_every` iterations (`lensdff.shared.grasping.features`).

Each result's target joints are the optimised joints pushed `contact_push_rad` further
in the primitive's closing direction (clipped to the hand's limits), as the paper's
impedance controller presses past the contact. Its pre-shape is the primitive's open
shape (c = 0), except for the primitives in `preshape_open_primitives` (tripod and hook):
there the optimised joints opened `preshape_open_rad` (0.1 rad, not past the open shape),
so the fingers start where the optimiser put them instead of sweeping in from fully open
(docs/benchmark.md, "The pre-shape"). Results are ranked by final energy; the service
plans `initial_per_grasp` times the grasps it is asked for and returns the best of them,
those reaching up from below (`max_approach_rise`) last.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from lensdff.planner.sampler import (
    SampledGrasps,
    SamplerConfig,
    check_primitive,
    sample_grasps,
)
from lensdff.shared.errors import BadRequestError
from lensdff.shared.grasping.features import (
    FeatureConfig,
    FeatureField,
    FieldReader,
    neighbour_planes,
    weighted_scalars_planes,
)
from lensdff.shared.hand.grasp import matrix_from_rotation_6d, rotation_6d_from_matrix
from lensdff.shared.hand.model import hand_model
from lensdff.shared.hand.params import (
    DOF_PER_FINGER,
    FINGER_LINK_SUFFIXES,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
)
from lensdff.shared.hand.primitives import joints_from_command, primitive_mapping
from lensdff.shared.hand.structure import PALM_ORIGIN_BASE_M
from lensdff.shared.hand.surface import pose_points
from lensdff.shared.messages import Grasp, Primitive
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlannerConfig:
    """Optimiser settings; paper defaults where the paper gives them."""

    n_init: int = 10  # initial grasps, optimised together (paper)
    # Ours, not the paper's: the service optimises `initial_per_grasp` initial grasps for
    # each grasp a request asks for and returns the ones of lowest final energy
    # (docs/benchmark.md, "More initial grasps"); 1 is the paper's 10 planned, 10 returned.
    # 16 held 23-24 more of 480 grasps than 8 on two sets of unused layouts; 32 no more.
    initial_per_grasp: int = 16
    # Ours, not the paper's: of those, grasps whose palm approach axis (x, toward the
    # object) rises more than this (its world z component; z is up, the table's normal)
    # come after the others, each group by energy: a hand reaching up from below holds
    # less often (docs/benchmark.md, "Approach from below"). inf: by energy alone.
    max_approach_rise: float = 0.15
    # The paper's 300 iterations for 10 grasps; ours 150 for 16 times as many: more initial
    # grasps held more often than more iterations at the same cost (docs/benchmark.md).
    iterations: int = 150
    lr: float = 1e-2  # Adam learning rate (paper)
    lambda_norm: float = 1e-2  # weight of E_norm (paper)
    # The optimiser's translation variable is t / translation_scale_m, so one Adam step of
    # size lr moves the palm about lr * translation_scale_m metres (1 mm by default).
    translation_scale_m: float = 0.1
    hand_points: int = 512  # hand-surface points sampled (`lensdff.shared.hand.surface`)
    # Read features only where the hand can touch an object: the fingers and the palm's
    # inner face (with the thumb mount), not the back and sides of the palm plate
    # (275 of the 512 default points).
    inner_side_only: bool = True
    torch_threads: int | None = 1  # intra-op threads while optimising (small tensors)
    fk_table_steps: int | None = 256  # finger points from an FK table (None: FK each step)
    features: FeatureConfig = field(default_factory=FeatureConfig)  # k, refresh_every, ...
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    # Ours, not the paper's: the table / scene-point penalty and the clearance ranking. On:
    # without it most planned hands start inside the table (pre-grasp penetration in 69 %
    # of the grasps on layouts 38-41); the paper's protocol, which has no table, does not
    # see it (docs/benchmark.md, "Grasps a robot could execute").
    use_collision: bool = True
    collision_weight: float = 1.0
    collision_margin_m: float = 0.01  # hand points closer than this to scene points
    collision_scale_m: float = 0.01  # depth unit of E_coll
    # With the penalty on: a pre-shape hand point this far below the table ranks the
    # grasp after the clear ones (the evaluator flags 5 mm as pre-grasp penetration).
    clearance_tolerance_m: float = 0.005
    contact_push_rad: float = 0.3  # target joints past the optimised ones (impedance)
    # Pre-shape (docs/benchmark.md, "The pre-shape"): for these primitives the optimised
    # joints opened `preshape_open_rad` against their closing direction, never past the
    # primitive's open shape (inf: the open shape itself); for the others the open shape.
    preshape_open_primitives: tuple[str, ...] = ("tripod", "hook")
    preshape_open_rad: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        if (
            self.n_init < 1
            or self.initial_per_grasp < 1
            or self.iterations < 0
            or self.hand_points < 1
        ):
            raise BadRequestError(
                "n_init, initial_per_grasp and hand_points must be at least 1 and "
                "iterations at least 0"
            )
        if not self.max_approach_rise >= -1.0:
            raise BadRequestError(
                "max_approach_rise is the z component of a unit vector: at least -1"
                f" (inf: rank by energy alone), got {self.max_approach_rise}"
            )
        if self.lr <= 0 or self.lambda_norm < 0 or self.translation_scale_m <= 0:
            raise BadRequestError("lr and translation_scale_m must be positive, lambda_norm >= 0")
        if not self.preshape_open_rad >= 0:
            raise BadRequestError(
                "preshape_open_rad must be >= 0 (inf: the open shape),"
                f" got {self.preshape_open_rad}"
            )
        object.__setattr__(self, "preshape_open_primitives", tuple(self.preshape_open_primitives))
        for primitive in self.preshape_open_primitives:
            check_primitive(primitive)

    def preshape_open_rad_of(self, primitive: str) -> float:
        """How far a planned grasp of `primitive` opens from its optimised joints (inf:
        it starts at the primitive's open shape)."""
        return self.preshape_open_rad if primitive in self.preshape_open_primitives else np.inf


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


def closing_direction(primitive: str) -> np.ndarray:
    """(15,) +1 / -1 where the primitive's command closes a joint that way, 0 if held."""
    return np.sign(primitive_mapping(primitive).mapping.sum(axis=1))


def pushed_target(primitive: str, joints: np.ndarray, push_rad: float) -> np.ndarray:
    """joints (..., 15) -> the closing target (..., 15): each joint a command moves goes
    `push_rad` further in its closing direction, clipped to the hand's limits."""
    closing = closing_direction(primitive)
    return np.clip(joints + push_rad * closing, JOINT_LOWER_RAD, JOINT_UPPER_RAD)


def opened_preshape(primitive: str, joints: np.ndarray, open_rad: float) -> np.ndarray:
    """joints (..., 15) -> the pre-shape (..., 15): each joint the primitive moves goes
    `open_rad` back against its closing direction, but not past the primitive's open
    shape; the joints it holds are at the open shape. open_rad = inf gives the open shape."""
    closing = closing_direction(primitive)
    open_shape = primitive_mapping(primitive).open_joints
    with np.errstate(invalid="ignore"):  # inf * 0 for held joints, replaced below
        opened = joints - open_rad * closing
    return np.where(
        closing > 0,
        np.maximum(opened, open_shape),
        np.where(closing < 0, np.minimum(opened, open_shape), open_shape),
    )


# ---- energies ---------------------------------------------------------------------------
class RankOneEnergy:
    """E_feat of rank-one fields, mean_j |a_j u_d - b_j u_t|^2 expanded on scalars:
    mean_j (a_j^2 |u_d|^2 + b_j^2 |u_t|^2 - 2 a_j b_j <u_d, u_t>), with what does not
    depend on the candidate (a, u_d, u_t) folded once."""

    def __init__(
        self, demo_scalars: torch.Tensor, demo_direction: torch.Tensor, test_direction: torch.Tensor
    ):
        """a (M,) demo scalars, u_d, u_t (D,)."""
        a = demo_scalars
        self.demo_term = a.square() * demo_direction.dot(demo_direction)  # (M,)
        self.cross = -2.0 * demo_direction.dot(test_direction) * a  # (M,)
        self.test_square = float(test_direction.dot(test_direction))

    def __call__(self, test_scalars: torch.Tensor) -> torch.Tensor:
        """b (B, M) test scalars -> E_feat (B,)."""
        b = test_scalars
        return (self.demo_term + (self.test_square * b + self.cross) * b).mean(-1)


def dense_energy(demo_features: torch.Tensor, test_features: torch.Tensor) -> torch.Tensor:
    """demo (M, D), test (B, M, D) -> E_feat (B,) = mean_j |f_d,j - f_t,j|^2."""
    return (test_features - demo_features[None]).square().sum(-1).mean(-1)


@dataclass(frozen=True)
class DenseNeighbours:
    """The D-dimensional features of each hand point's k neighbours, reduced to what
    E_feat needs between two neighbour searches. With f_t,j = sum_i w_ji f_ji,
    |f_t,j - f_d,j|^2 = w_j^T G_j w_j - 2 w_j^T c_j + |f_d,j|^2, G_j = F_j F_j^T (k, k),
    c_j = F_j f_d,j (k,): each iteration then costs O(k^2) per hand point, not O(k D)."""

    gram: torch.Tensor  # (B, M, k, k) float64, neighbour feature inner products
    cross: torch.Tensor  # (B, M, k) float64, neighbour features . the demo's at that point
    demo_square: torch.Tensor  # (M,) float64, |f_d,j|^2

    @classmethod
    def of(cls, neighbour_features: torch.Tensor, demo_features: torch.Tensor) -> DenseNeighbours:
        """neighbour features (B, M, k, D), demo features (M, D). The products in the
        features' own precision, the quadratic form of `energy` in float64."""
        F = neighbour_features
        return cls(
            gram=(F @ F.transpose(-1, -2)).double(),
            cross=(F @ demo_features[None, :, :, None])[..., 0].double(),
            demo_square=demo_features.double().square().sum(-1),
        )

    def energy(self, weights: torch.Tensor) -> torch.Tensor:
        """weights (B, M, k) -> E_feat (B,), equal to `dense_energy` of the weighted sums."""
        w = weights.double()
        quadratic = (w[..., None, :] @ self.gram @ w[..., :, None])[..., 0, 0]
        squared = quadratic - 2.0 * (w * self.cross).sum(-1) + self.demo_square
        return squared.clamp_min(0.0).mean(-1).to(weights.dtype)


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


class HandPoints:
    """The hand-surface points the energy reads features at, as a differentiable function
    of the palm pose and the primitive command.

    Every finger is driven by one command of the primitive (or held), so a finger point's
    position in the hand base frame depends on one scalar c in [0, 1]. With
    `fk_table_steps` set, those positions are tabulated by the forward kinematics at
    c = 0, 1/S, ..., 1 once and read by linear interpolation (exact at the grid, a few
    micrometres between; the gradient is the table's slope): a handful of tensor ops per
    iteration instead of the whole FK chain. With None, the FK runs at every call.

    Inside the optimiser the points travel as planes, (B, 3, M): the palm's rigid motion
    is then one (3, 3) @ (3, M) product per grasp, several times faster on a CPU than
    (M, 3) @ (3, 3), and `weighted_scalars_planes` reads them without a copy.
    """

    def __init__(self, config: PlannerConfig, primitive: str):
        self.primitive = primitive
        self.model = hand_model(config.hand_points)
        points_link = self.model.points_link
        link_index = self.model.link_index
        keep = torch.ones(len(link_index), dtype=torch.bool)
        if config.inner_side_only:
            inner_face_x = float(PALM_ORIGIN_BASE_M[0]) - 1e-3
            keep = (link_index != 0) | (points_link[:, 0] >= inner_face_x)
        palm = keep & (link_index == 0)
        finger = keep & (link_index != 0)
        # Which of the hand model's points these are, in the order `world` returns them.
        self.point_ids = torch.cat([torch.nonzero(palm)[:, 0], torch.nonzero(finger)[:, 0]])
        self.palm_points_base = points_link[palm]  # (P, 3), palm link frame = base frame
        self.palm_planes_base = self.palm_points_base.T.contiguous()  # (3, P)
        self.finger_points_link = points_link[finger]  # (F, 3) in their links' frames
        self.finger_link_index = link_index[finger]  # (F,)
        self.steps = config.fk_table_steps
        # The pre-shape `preshape_base_planes` gives, once `set_preshape` chose it: the
        # open shape's points (B = 1), or a table of the opened joints', or neither (FK at
        # every call).
        self.preshape_open_rad: float | None = None
        self.open_planes_base: torch.Tensor | None = None
        self.preshape_table: torch.Tensor | None = None
        # (15,) the closing direction and open shape, for the pre-shape.
        self.closing = torch.as_tensor(closing_direction(primitive), dtype=torch.float32)
        self.open_joints = torch.as_tensor(
            primitive_mapping(primitive).open_joints, dtype=torch.float32
        )
        if self.steps is not None:
            self._build_table(self.steps)

    def _build_table(self, steps: int) -> None:
        mapping = primitive_mapping(self.primitive)
        grid = torch.linspace(0.0, 1.0, steps + 1)
        self.grid_joints = joints_from_command(  # (S + 1, 15), the joints of c = i / S
            self.primitive, grid[:, None].expand(-1, mapping.command_dim).contiguous()
        )
        self.table = self._tabulate(self.grid_joints)  # ((S + 1) * F, 3) base frame
        # Which command moves each finger point (held fingers: any, their rows are constant).
        finger_of_link = (self.finger_link_index - 1) // len(FINGER_LINK_SUFFIXES)
        column = np.zeros(len(finger_of_link), dtype=np.int64)
        for point, finger in enumerate(finger_of_link.tolist()):
            rows = slice(finger * DOF_PER_FINGER, (finger + 1) * DOF_PER_FINGER)
            driven = np.flatnonzero(np.any(mapping.mapping[rows] != 0.0, axis=0))
            column[point] = int(driven[0]) if len(driven) else 0
        self.column = torch.from_numpy(column)
        self.point_offset = torch.arange(len(column))

    def _tabulate(self, grid_joints: torch.Tensor) -> torch.Tensor:
        """Joints (S + 1, 15) on the command grid -> the table ((S + 1) * F, 3)."""
        with torch.no_grad():
            return self._fingers_fk(grid_joints.float()).reshape(-1, 3)

    def set_preshape(self, open_rad: float) -> None:
        """The pre-shape `preshape_base_planes` gives: `opened_preshape` of the command's
        joints by `open_rad`; inf: the open shape, one constant hand. With an FK table it
        is tabulated as well (each finger's opened joints are again a function of its own
        command alone), so it costs a table read per iteration instead of the FK chain."""
        self.preshape_open_rad = open_rad
        self.open_planes_base = self.preshape_table = None
        if not np.isfinite(open_rad):
            with torch.no_grad():
                open_fingers = self._fingers_fk(self.open_joints[None])
            self.open_planes_base = self.base_planes_of_fingers(open_fingers)
        elif self.steps is not None:
            opened = opened_preshape(self.primitive, self.grid_joints.double().numpy(), open_rad)
            self.preshape_table = self._tabulate(torch.from_numpy(opened))

    def _fingers_fk(self, joints: torch.Tensor) -> torch.Tensor:
        rotation, position = self.model.kinematics.rotations_positions(joints)
        return pose_points(rotation, position, self.finger_points_link, self.finger_link_index)

    def _fingers_table(self, command: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """command (B, k) -> finger points (B, F, 3) base frame, interpolated in `table`."""
        assert self.steps is not None, "no FK table"
        scaled = command.clamp(0.0, 1.0).index_select(1, self.column) * self.steps  # (B, F)
        lower = scaled.detach().floor().clamp(0, self.steps - 1)
        fraction = (scaled - lower)[..., None]
        row = lower.long() * len(self.column) + self.point_offset
        below = table.index_select(0, row.reshape(-1)).reshape(*row.shape, 3)
        above = table.index_select(0, (row + len(self.column)).reshape(-1))
        return below + fraction * (above.reshape(*row.shape, 3) - below)

    def preshape_base_planes(
        self, command: torch.Tensor, joints: torch.Tensor | None
    ) -> torch.Tensor:
        """The hand (B, 3, M) in the base frame at the pre-shape (`set_preshape`) a grasp
        of this command (B, k) starts from; its joints (B, 15) are read only where
        neither the open shape nor a table gives it (None otherwise)."""
        assert self.preshape_open_rad is not None, "set_preshape first"
        if self.open_planes_base is not None:
            return self.open_planes_base.expand(len(command), -1, -1)
        if self.preshape_table is not None:
            return self.base_planes_of_fingers(self._fingers_table(command, self.preshape_table))
        assert joints is not None, "without an FK table the pre-shape is read from the joints"
        closing, open_joints = self.closing.to(joints.dtype), self.open_joints.to(joints.dtype)
        opened = joints - self.preshape_open_rad * closing
        pre = torch.where(
            closing > 0,
            torch.maximum(opened, open_joints),
            torch.where(closing < 0, torch.minimum(opened, open_joints), open_joints),
        )
        return self.base_planes_of_fingers(self._fingers_fk(pre))

    @property
    def num_points(self) -> int:
        return int(len(self.palm_points_base) + len(self.finger_points_link))

    @property
    def needs_joints(self) -> bool:
        """Whether `base_planes` reads the joints (FK at every call) or only the command."""
        return self.steps is None

    def world_fk(self, joints: torch.Tensor, T_world_palm: torch.Tensor) -> torch.Tensor:
        """Any joints (B, 15), T_world_palm (B, 4, 4) -> points_world (B, M, 3) by FK."""
        planes = self.base_planes_of_fingers(self._fingers_fk(joints))
        return self.planes_to_world(planes, T_world_palm).transpose(1, 2).contiguous()

    def world(
        self, command: torch.Tensor, joints: torch.Tensor | None, T_world_palm: torch.Tensor
    ) -> torch.Tensor:
        """command (B, k), its joints (B, 15) (None if not `needs_joints`), T_world_palm
        (B, 4, 4) -> points_world (B, M, 3), palm points first."""
        planes = self.planes_to_world(self.base_planes(command, joints), T_world_palm)
        return planes.transpose(1, 2).contiguous()

    def base_planes(self, command: torch.Tensor, joints: torch.Tensor | None) -> torch.Tensor:
        """command (B, k), its joints (B, 15) or None -> points (B, 3, M) in the hand
        base frame, palm points first."""
        if self.steps is None:
            assert joints is not None, "without an FK table the points are read from the joints"
            return self.base_planes_of_fingers(self._fingers_fk(joints))
        return self.base_planes_of_fingers(self._fingers_table(command, self.table))

    def base_planes_of_fingers(self, fingers_base: torch.Tensor) -> torch.Tensor:
        """Finger points (B, F, 3) base frame -> the hand's points (B, 3, M), palm first."""
        palm = self.palm_planes_base.expand(len(fingers_base), -1, -1)
        return torch.cat([palm, fingers_base.transpose(1, 2)], dim=2)

    def planes_to_world(
        self, planes_base: torch.Tensor, T_world_palm: torch.Tensor
    ) -> torch.Tensor:
        """Points (B, 3, M) in the hand base frame -> (B, 3, M) world."""
        T_world_base = self.model.base_in_world(T_world_palm)
        return T_world_base[:, :3, :3] @ planes_base + T_world_base[:, :3, 3:]


class _Problem:
    """The batch of reduced grasps and everything the energy needs, as tensors."""

    def __init__(
        self,
        demo_field: FeatureField,
        demo: DemoGrasp,
        test_field: FeatureField,
        primitive: Primitive,
        initial: SampledGrasps,
        config: PlannerConfig,
        table_z: float | None,
        scene_points: np.ndarray | None,
    ):
        self.config = config
        self.primitive = primitive
        self.hand = HandPoints(config, primitive)
        self.test = FieldReader(test_field, config.features)
        self.rank_one = demo_field.rank_one and test_field.rank_one
        demo_reader = FieldReader(demo_field, config.features)
        with torch.no_grad():
            # The demo's own joints, not a command's: exact FK.
            demo_points = self.hand.world_fk(
                torch.as_tensor(demo.joints[None], dtype=torch.float32),
                torch.as_tensor(demo.T_world_palm[None], dtype=torch.float32),
            )
            if self.rank_one:
                self.feature_energy = RankOneEnergy(
                    demo_reader.scalars(demo_points)[0],  # a (M,)
                    torch.as_tensor(demo_field.direction),
                    torch.as_tensor(test_field.direction),
                )
            else:
                self.demo_features = demo_reader.features(demo_points)[0]  # (M, D)

        T0 = torch.as_tensor(initial.T_world_palm, dtype=torch.float32)
        self.initial_x = T0[:, :3, 0].clone()  # (B, 3) the normal-based palm x
        scale = config.translation_scale_m
        self.translation = (T0[:, :3, 3] / scale).clone().requires_grad_(True)
        self.rotation_6d = rotation_6d_from_matrix(T0[:, :3, :3]).clone().requires_grad_(True)
        self.command = (
            torch.as_tensor(initial.command, dtype=torch.float32).clone().requires_grad_(True)
        )
        self.table_z = table_z
        self.clear_hand: HandPoints | None = None
        if config.use_collision:
            # The table penalty reads the whole hand, not only the feature points.
            self.clear_hand = HandPoints(replace(config, inner_side_only=False), primitive)
            # The feature points are a subset of the whole hand's, posed the same way: pose
            # the whole hand once per step and pick them out (`feature_of_whole`).
            position = {int(i): k for k, i in enumerate(self.clear_hand.point_ids)}
            self.feature_of_whole = torch.tensor([position[int(i)] for i in self.hand.point_ids])
            self.clear_hand.set_preshape(config.preshape_open_rad_of(primitive))
        self.scene_tree = None
        self.scene_nearest: torch.Tensor | None = None  # (B, 3, 2 M'), per neighbour search
        if scene_points is not None and len(scene_points) > 0:
            self.scene_points_t = torch.as_tensor(np.asarray(scene_points, dtype=np.float32))
            self.scene_tree = cKDTree(np.asarray(scene_points, dtype=np.float64))
        self.index: torch.Tensor | None = None

    def parameters(self) -> list[torch.Tensor]:
        return [self.translation, self.rotation_6d, self.command]

    def pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        """-> joints (B, 15), T_world_palm (B, 4, 4)."""
        return joints_from_command(self.primitive, self.command), self.palm_pose()

    def palm_pose(self) -> torch.Tensor:
        """-> T_world_palm (B, 4, 4)."""
        rotation = matrix_from_rotation_6d(self.rotation_6d)
        translation = self.translation * self.config.translation_scale_m
        top = torch.cat([rotation, translation[..., None]], dim=-1)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(len(top), 1, 4)
        return torch.cat([top, bottom], 1)

    def refresh(self, points_planes: torch.Tensor) -> None:
        """Search neighbours for the current hand points (B, 3, M) world; cache what they
        give."""
        self.index = self.test.neighbours(points_planes.transpose(1, 2))
        self.neighbour_points = self.test.gather_points(self.index)
        if self.rank_one:
            self.neighbour_scalars = self.test.gather_scalars(self.index)
            self.neighbour_planes = neighbour_planes(self.neighbour_points)
        else:
            features = self.test.feature_values.index_select(0, self.index.reshape(-1))
            self.dense = DenseNeighbours.of(
                features.reshape(*self.index.shape, -1), self.demo_features
            )

    def energies(self, refresh: bool) -> dict[str, torch.Tensor]:
        """Per-grasp energies (B,) each: e_feat, e_norm, e_collision, energy."""
        T_world_palm = self.palm_pose()
        # The joints are needed in the loop only where the points come from the FK.
        needs_joints = self.hand.needs_joints
        joints = joints_from_command(self.primitive, self.command) if needs_joints else None
        hand = None
        if self.clear_hand is not None:
            # The whole hand as optimised and in its pre-shape, posed together.
            base = torch.cat(
                [
                    self.clear_hand.base_planes(self.command, joints),
                    self.clear_hand.preshape_base_planes(self.command, joints),
                ],
                dim=2,
            )
            hand = self.clear_hand.planes_to_world(base, T_world_palm)  # (B, 3, 2 M')
            points = hand.index_select(2, self.feature_of_whole)  # (B, 3, M)
        else:
            points = self.hand.planes_to_world(
                self.hand.base_planes(self.command, joints), T_world_palm
            )  # (B, 3, M)
        if refresh or self.index is None:
            self.refresh(points)
        if self.rank_one:
            test_scalars = weighted_scalars_planes(
                points.transpose(0, 1),
                self.neighbour_planes,
                self.neighbour_scalars,
                self.config.features,
            )
            e_feat = self.feature_energy(test_scalars)
        else:
            weights = self.test.weights(points.transpose(1, 2), self.neighbour_points)
            e_feat = self.dense.energy(weights)
        e_norm = 1.0 - (T_world_palm[:, :3, 0] * self.initial_x).sum(-1)
        energy = e_feat + self.config.lambda_norm * e_norm
        e_collision = torch.zeros_like(e_feat)
        if hand is not None:
            e_collision = self.collision(hand, refresh)
            energy = energy + self.config.collision_weight * e_collision
        return {"energy": energy, "e_feat": e_feat, "e_norm": e_norm, "e_collision": e_collision}

    def collision(self, hand: torch.Tensor, refresh: bool = True) -> torch.Tensor:
        """The whole hand (B, 3, 2 M') world, as optimised and in its pre-shape -> (B,)
        mean squared depth (units of collision_scale_m) of its points below the table and
        within `collision_margin_m` of other scene points (nearest ones searched again
        when `refresh`)."""
        depth = torch.zeros(len(hand), hand.shape[-1])
        if self.table_z is not None:
            depth = torch.relu(self.table_z - hand[:, 2])
        if self.scene_tree is not None:
            if refresh or self.scene_nearest is None:
                flat = hand.detach().transpose(1, 2).reshape(-1, 3)
                # Only neighbours that can come within the margin before the next search
                # matter; the bounded search skips the rest (found = index < S).
                _, nearest = self.scene_tree.query(
                    flat.numpy(),
                    k=1,
                    distance_upper_bound=4.0 * self.config.collision_margin_m,
                    workers=self.config.features.search_workers,
                )
                index = torch.from_numpy(np.asarray(nearest))
                found = (index < len(self.scene_points_t))[:, None]
                far = flat + 1.0  # a stand-in 1.7 m away: no penalty
                near = self.scene_points_t[index.clamp(max=len(self.scene_points_t) - 1)]
                nearest_points = torch.where(found, near, far).reshape(len(hand), -1, 3)
                self.scene_nearest = nearest_points.transpose(1, 2).contiguous()
            # Summed squares, not `norm(dim=1)`: a strided norm over the length-3 axis is 17
            # times slower here; the floor keeps the gradient finite on a scene point.
            distance = ((hand - self.scene_nearest).square().sum(1) + 1e-12).sqrt()
            depth = depth + torch.relu(self.config.collision_margin_m - distance)
        return (depth / self.config.collision_scale_m).square().mean(-1)

    def project(self) -> None:
        with torch.no_grad():
            self.command.clamp_(0.0, 1.0)


def optimize(
    demo_field: FeatureField,
    demo_grasp: DemoGrasp,
    test_field: FeatureField,
    primitive: str,
    config: PlannerConfig = PlannerConfig(),
    table_z: float | None = None,
    scene_points: np.ndarray | None = None,
    initial: SampledGrasps | None = None,
) -> list[PlannedGrasp]:
    """Optimise `config.n_init` normal-based initial grasps on the test field toward the
    demo grasp's features; returns them ranked by final energy, lowest first.

    demo_field, test_field: `FeatureField`s of the same feature dimension (rank-one form for the
    scalar path); table_z: world z of the table top (world z up) for the sampler's check
    and the collision penalty; scene_points: (S, 3) world points of *other* objects, for the
    collision penalty; initial: grasps to start from instead of sampling (for tests and
    comparisons). BadRequestError for mismatched fields, an unknown primitive or a demo
    grasp of another primitive.
    """
    primitive = _check_inputs(demo_field, test_field, demo_grasp, primitive)
    if initial is None:
        initial = sample_grasps(
            test_field.points,
            test_field.normals,
            primitive,
            config.n_init,
            rng=config.seed,
            config=config.sampler,
            table_z=table_z,
        )
    elif initial.primitive != primitive:
        raise BadRequestError(f"initial grasps are {initial.primitive!r}, not {primitive!r}")
    threads = torch.get_num_threads()
    if config.torch_threads is not None:
        torch.set_num_threads(config.torch_threads)
    try:
        problem = _Problem(
            demo_field, demo_grasp, test_field, primitive, initial, config, table_z, scene_points
        )
        return _run(problem, config, demo_grasp.demo_id)
    finally:
        torch.set_num_threads(threads)


def plan_grasps(
    demo_field: FeatureField,
    demo_grasp: DemoGrasp,
    test_field: FeatureField,
    primitive: str,
    num_grasps: int,
    config: PlannerConfig = PlannerConfig(),
    table_z: float | None = None,
    scene_points: np.ndarray | None = None,
) -> list[PlannedGrasp]:
    """What the planner service returns for a request of `num_grasps`: that many times
    `config.initial_per_grasp` initial grasps optimised together (`optimize`), ranked by
    `approach_ranked` (and, with the collision penalty on, `clearance_ranked`), the first
    `num_grasps`. scene_points: (S, 3) world points of other objects, for the penalty."""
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
    )
    ranked = approach_ranked(planned, config.max_approach_rise)
    if config.use_collision and table_z is not None:
        ranked = clearance_ranked(ranked, table_z, config.clearance_tolerance_m)
    return ranked[:num_grasps]


def preshape_depth_below(grasps: list[PlannedGrasp], table_z: float) -> np.ndarray:
    """(n,) how far (m, >= 0) each grasp's pre-shape hand reaches below the table plane
    `table_z` (world z up): the deepest of its whole-hand surface points."""
    if not grasps:
        return np.zeros(0)
    model = hand_model(PlannerConfig.hand_points)
    with torch.no_grad():
        points = model.surface_points_world(
            torch.as_tensor(np.stack([g.joints_pre for g in grasps]), dtype=torch.float32),
            torch.as_tensor(np.stack([g.T_world_palm for g in grasps]), dtype=torch.float32),
        )
    return np.maximum(0.0, table_z - points[..., 2].min(dim=1).values.numpy().astype(np.float64))


def clearance_ranked(
    grasps: list[PlannedGrasp], table_z: float, tolerance_m: float
) -> list[PlannedGrasp]:
    """`grasps` with those whose pre-shape reaches more than `tolerance_m` below the table
    moved after the others (a stable sort: each group keeps its order)."""
    deep = preshape_depth_below(grasps, table_z) > tolerance_m
    return [grasps[i] for i in np.argsort(deep, kind="stable")]


def approach_rise(grasp: PlannedGrasp) -> float:
    """World z (up) component of the palm's approach axis: -1 straight down onto the
    object, 0 level, +1 reaching straight up from below."""
    return float(grasp.T_world_palm[2, 0])


def approach_ranked(grasps: list[PlannedGrasp], max_rise: float) -> list[PlannedGrasp]:
    """Energy-ranked `grasps` with those rising more than `max_rise` moved after the
    others (a stable sort on one flag: each group keeps its energy order)."""
    return sorted(grasps, key=lambda grasp: approach_rise(grasp) > max_rise)


def _run(problem: _Problem, config: PlannerConfig, demo_id: str | None) -> list[PlannedGrasp]:
    # fused: one kernel for all parameters' updates (the same Adam, a third of its time).
    optimiser = torch.optim.Adam(problem.parameters(), lr=config.lr, fused=True)
    refresh_every = config.features.refresh_every
    for iteration in range(config.iterations):
        energy = problem.energies(refresh=iteration % refresh_every == 0)["energy"]
        optimiser.zero_grad(set_to_none=True)
        energy.sum().backward()
        optimiser.step()
        problem.project()
    with torch.no_grad():
        final = problem.energies(refresh=True)
        joints, T_world_palm = problem.pose()
    logger.debug("optimised %d grasps: energies %s", len(joints), final["energy"].tolist())
    return _ranked(problem, joints.numpy(), T_world_palm.numpy(), final, demo_id)


def _ranked(
    problem: _Problem,
    joints: np.ndarray,
    T_world_palm: np.ndarray,
    energies: dict[str, torch.Tensor],
    demo_id: str | None,
) -> list[PlannedGrasp]:
    primitive = problem.primitive
    joints = joints.astype(np.float64)  # (n, 15)
    pre = opened_preshape(primitive, joints, problem.config.preshape_open_rad_of(primitive))
    target = pushed_target(primitive, joints, problem.config.contact_push_rad)
    command = problem.command.detach().numpy().astype(np.float64)
    values = {name: tensor.numpy().astype(np.float64) for name, tensor in energies.items()}
    order = np.argsort(values["energy"], kind="stable")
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
        for i in order
    ]


def _rigid(T: np.ndarray) -> np.ndarray:
    """(4, 4) float32 pose -> float64 with its rotation re-orthonormalised (float drift)."""
    T = np.asarray(T, dtype=np.float64).copy()
    u, _, vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = u @ vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def sample_only(
    test_field: FeatureField,
    primitive: str,
    config: PlannerConfig = PlannerConfig(),
    table_z: float | None = None,
) -> list[PlannedGrasp]:
    """The paper's "grasp sampler" baseline: `config.n_init` normal-based grasps, not
    optimised. Target joints: the primitive's closed shape pushed past by
    `contact_push_rad` (the sampler knows no contact); pre-shape: the sampled joints."""
    if not isinstance(test_field, FeatureField):
        raise BadRequestError(f"test_field must be a FeatureField, got {type(test_field).__name__}")
    primitive = check_primitive(primitive)
    grasps = sample_grasps(
        test_field.points,
        test_field.normals,
        primitive,
        config.n_init,
        rng=config.seed,
        config=config.sampler,
        table_z=table_z,
    )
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
