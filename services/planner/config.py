"""Planner settings: one class, `PlannerSettings`, read from `LENSDFF_PLANNER_<FIELD>`.

Each scalar and name-list field of `PlannerConfig` is a variable, e.g.
LENSDFF_PLANNER_ITERATIONS=300, LENSDFF_PLANNER_USE_COLLISION=0,
LENSDFF_PLANNER_PRESHAPE_OPEN_PRIMITIVES=tripod,hook (empty: none). The defaults are the
paper's where the paper gives them (docs/method.md). A value outside a field's range, a
boolean typo or `nan` is a `SettingsError` naming the variable and the values it takes.

`PlannerConfig` is what the optimiser consumes: a frozen dataclass with the same fields
(and the nested feature-reader and sampler settings), its defaults taken from
`PlannerSettings`; `planner_config` builds it from the environment.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from lensdff.planner.sampler import SamplerConfig, check_primitive
from lensdff.shared.errors import BadRequestError
from lensdff.shared.grasping.features import FeatureConfig
from lensdff.shared.messages import Primitive
from lensdff.shared.settings import Settings, load_settings
from pydantic import AfterValidator, BeforeValidator, Field
from pydantic_settings import NoDecode, SettingsConfigDict

ENV_PREFIX = "LENSDFF_PLANNER_"


def _split_commas(value: Any) -> Any:
    if isinstance(value, str):
        return tuple(part.strip() for part in value.split(",") if part.strip())
    return value


def _not_nan(value: float) -> float:
    if math.isnan(value):
        raise ValueError("expected a number or inf, not nan")
    return value


def _at_least(lower: float) -> AfterValidator:
    def check(value: float) -> float:
        if not value >= lower:
            raise ValueError(f"expected a number >= {lower:g} or inf")
        return value

    return AfterValidator(check)


# A float that may be `inf` (a setting's "off"), never nan.
FloatOrInf = Annotated[float, Field(allow_inf_nan=True), AfterValidator(_not_nan)]
# Primitive names, `a,b,c` in the environment (empty: none).
PrimitiveList = Annotated[tuple[Primitive, ...], NoDecode, BeforeValidator(_split_commas)]
# Iteration counts, `10,20,40` in the environment (empty: none).
IterationList = Annotated[tuple[int, ...], NoDecode, BeforeValidator(_split_commas)]

DEVICE_PATTERN = r"^(cpu|cuda(:[0-9]+)?)$"


class PlannerSettings(Settings):
    """The planner's `LENSDFF_PLANNER_<FIELD>` variables (docs/method.md for the terms)."""

    # Merged with Settings' own. An empty variable is a value here, not unset: an empty
    # LENSDFF_PLANNER_PRESHAPE_OPEN_PRIMITIVES names no primitive.
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, env_ignore_empty=False)

    n_init: int = Field(10, ge=1, description="initial grasps optimised together (paper)")
    # Ours: `initial_per_grasp` initial grasps per grasp asked for, the lowest-energy ones
    # returned; 1 is the paper's.
    # Chosen by measurement: docs/experiments/2026-12-13-initial-grasps.md.
    initial_per_grasp: int = Field(16, ge=1, description="initial grasps per returned grasp")
    # Ours: grasps whose palm approach axis (x, toward the object) rises more than this
    # (its world z component; z is up) are ranked after the others, each group by energy.
    # inf: by energy alone.
    # Chosen by measurement: docs/experiments/2026-12-13-approach-rule.md.
    max_approach_rise: Annotated[FloatOrInf, _at_least(-1.0)] = Field(
        0.15, description="approach z above which a grasp ranks last (inf: never)"
    )
    # The paper's 300 for 10 grasps; ours 150 for more initial grasps.
    # Chosen by measurement: docs/experiments/2026-12-13-initial-grasps.md.
    iterations: int = Field(150, ge=1, description="Adam iterations")
    lr: float = Field(1e-2, gt=0, description="Adam learning rate (paper)")
    lambda_norm: float = Field(1e-2, ge=0, description="weight of E_norm (paper)")
    # The optimiser's translation variable is t / translation_scale_m: one Adam step of
    # size lr moves the palm about lr * translation_scale_m metres (1 mm by default).
    translation_scale_m: float = Field(0.1, gt=0, description="palm translation unit (m)")
    hand_points: int = Field(512, ge=1, description="hand-surface points sampled")
    # Features are read only where the hand can touch an object: the fingers and the
    # palm's inner face (with the thumb mount), not the back and sides of the palm plate.
    inner_side_only: bool = Field(True, description="feature points on the inner side only")
    # Ours: successive halving. After each of these iterations the batch keeps the better
    # `halving_keep` of its initial grasps (approach rule, then energy: `ranking`) and
    # optimises only those on; never fewer than `survivors_per_grasp` per grasp asked for.
    # Empty: every initial grasp runs all `iterations` (the paper's loop).
    # Chosen by measurement: docs/experiments/2026-12-24-successive-halving.md.
    halving_rungs: IterationList = Field(
        (10, 30, 60), description="iterations after which the batch is cut (empty: never)"
    )
    halving_keep: float = Field(0.5, gt=0, le=1, description="share of the batch a cut keeps")
    survivors_per_grasp: int = Field(2, ge=1, description="initial grasps left per grasp asked")
    # Intra-op threads of the planner process, set once when the service starts; 0: the
    # cores divided among its worker threads (at least 1 each), so that concurrent
    # requests do not oversubscribe the cores.
    torch_threads: int = Field(0, ge=0, description="intra-op threads (0: cores / workers)")
    # Where the optimisation runs: cpu, cuda or cuda:N. The KD-tree neighbour searches stay
    # on the host (every `refresh_every` iterations); everything else runs on the device.
    device: str = Field(
        "cpu", pattern=DEVICE_PATTERN, description="torch device: cpu, cuda, cuda:N"
    )
    fk_table_steps: int = Field(256, ge=1, description="FK table steps of the finger points")
    # Ours: the table / scene-point penalty E_coll and the clearance ranking; the paper's
    # protocol has no table.
    # Chosen by measurement: docs/experiments/2026-12-14-collision-penalty.md.
    use_collision: bool = Field(True, description="the collision penalty E_coll")
    collision_weight: float = Field(1.0, ge=0, description="weight of E_coll")
    collision_margin_m: float = Field(0.01, ge=0, description="clearance to scene points (m)")
    collision_scale_m: float = Field(0.01, gt=0, description="depth unit of E_coll (m)")
    # A pre-shape hand point this far below the table ranks the grasp after the clear
    # ones (the evaluator flags 5 mm as pre-grasp penetration).
    clearance_tolerance_m: float = Field(0.005, ge=0, description="pre-shape depth ranked last")
    contact_push_rad: float = Field(0.3, ge=0, description="target joints past contact (rad)")
    # Pre-shape: for these primitives the optimised joints opened `preshape_open_rad`
    # against their closing direction, never past the primitive's open shape (inf: the
    # open shape itself); for the others the open shape.
    # Chosen by measurement: docs/experiments/2026-12-13-preshape.md.
    preshape_open_primitives: PrimitiveList = Field(
        ("tripod", "hook"), description="primitives that start from their optimised joints"
    )
    preshape_open_rad: Annotated[FloatOrInf, _at_least(0.0)] = Field(
        0.1, description="how far those open from the optimised joints (rad; inf: open shape)"
    )
    seed: int = Field(0, ge=0, description="random seed of the initial grasps")

    def to_config(self) -> PlannerConfig:
        return PlannerConfig(**self.model_dump())


_DEFAULT: dict[str, Any] = {
    name: item.default for name, item in PlannerSettings.model_fields.items()
}


@dataclass(frozen=True)
class PlannerConfig:
    """What the optimiser reads: `PlannerSettings`' fields (same defaults), where code may
    also set `fk_table_steps` to None and `iterations` to 0, and the nested feature-reader
    and sampler settings. `torch_threads` is the service's, read when it starts
    (`optimize` leaves the process's thread count alone)."""

    n_init: int = _DEFAULT["n_init"]
    initial_per_grasp: int = _DEFAULT["initial_per_grasp"]
    max_approach_rise: float = _DEFAULT["max_approach_rise"]
    iterations: int = _DEFAULT["iterations"]
    lr: float = _DEFAULT["lr"]
    lambda_norm: float = _DEFAULT["lambda_norm"]
    translation_scale_m: float = _DEFAULT["translation_scale_m"]
    hand_points: int = _DEFAULT["hand_points"]
    inner_side_only: bool = _DEFAULT["inner_side_only"]
    halving_rungs: tuple[int, ...] = _DEFAULT["halving_rungs"]
    halving_keep: float = _DEFAULT["halving_keep"]
    survivors_per_grasp: int = _DEFAULT["survivors_per_grasp"]
    torch_threads: int = _DEFAULT["torch_threads"]
    device: str = _DEFAULT["device"]
    fk_table_steps: int | None = _DEFAULT["fk_table_steps"]  # None: FK at each step
    features: FeatureConfig = field(default_factory=FeatureConfig)  # k, refresh_every, ...
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    use_collision: bool = _DEFAULT["use_collision"]
    collision_weight: float = _DEFAULT["collision_weight"]
    collision_margin_m: float = _DEFAULT["collision_margin_m"]
    collision_scale_m: float = _DEFAULT["collision_scale_m"]
    clearance_tolerance_m: float = _DEFAULT["clearance_tolerance_m"]
    contact_push_rad: float = _DEFAULT["contact_push_rad"]
    preshape_open_primitives: tuple[str, ...] = _DEFAULT["preshape_open_primitives"]
    preshape_open_rad: float = _DEFAULT["preshape_open_rad"]
    seed: int = _DEFAULT["seed"]

    def __post_init__(self) -> None:
        # A request's values (n_init, seed) and code's replace() land here: the settings
        # class checked the environment's already.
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
        rungs = tuple(int(r) for r in self.halving_rungs)
        if any(r < 1 for r in rungs) or list(rungs) != sorted(set(rungs)):
            raise BadRequestError(
                f"halving_rungs must be increasing iteration counts >= 1, got {rungs}"
            )
        object.__setattr__(self, "halving_rungs", rungs)
        if not 0.0 < self.halving_keep <= 1.0 or self.survivors_per_grasp < 1:
            raise BadRequestError(
                "halving_keep must be in (0, 1] and survivors_per_grasp at least 1, got "
                f"{self.halving_keep}, {self.survivors_per_grasp}"
            )
        for primitive in self.preshape_open_primitives:
            check_primitive(primitive)

    def preshape_open_rad_of(self, primitive: str) -> float:
        """How far a planned grasp of `primitive` opens from its optimised joints (inf:
        it starts at the primitive's open shape)."""
        return self.preshape_open_rad if primitive in self.preshape_open_primitives else np.inf


def planner_config(env: Mapping[str, str] | None = None) -> PlannerConfig:
    """`PlannerConfig` from the `LENSDFF_PLANNER_*` variables of `env` (else os.environ).

    Raises `SettingsError` naming each bad variable and the values it takes."""
    return load_settings(PlannerSettings, env).to_config()


# The defaults, for functions' default arguments.
DEFAULT_CONFIG = PlannerConfig()
