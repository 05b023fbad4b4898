"""The typed messages the LensDFF services exchange.

Top-level messages (requests and replies) derive from `Message` and carry
`schema_version`; the parts they are built from derive from `Part`. Unknown fields are
refused (a misspelt field is a `bad_request`, not silently ignored). Array fields name
their dtype, shape and frame; see `arrays.py` for what is checked and `codec.py` for how
they travel.

Every float, scalar or array, is finite: `Part` refuses NaN and ±inf in every float
field (also inside lists and maps, and a JSON number such as 1e400 that parses to inf),
and every float array type below is `finite=True`. Physical quantities also have ranges
(the `MAX_*` constants and the annotated scalar types below); each range is in the
field's JSON Schema description (`lensdff schema`).

Frames: `*_world` is the world (table) frame, z up, metres; `T_a_b` maps points in frame b
to frame a (`p_a = T_a_b @ p_b`); cameras use the OpenCV convention (x right, y down,
z forward).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from lensdff.shared.arrays import ArraySpec
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

SCHEMA_VERSION = 1

# The five grasp primitives of the paper; the primitive table (joint mappings) keys on these.
Primitive = Literal["hook", "cylindrical", "pinch", "tripod", "lumbrical"]
PRIMITIVES: tuple[str, ...] = Primitive.__args__  # type: ignore[attr-defined]
NUM_HAND_JOINTS = 15  # DLR/HIT Hand II: 5 fingers x (abduction, proximal, medial=distal)

# ---- array field types: dtype, shape, frame -----------------------------------------
RGBImage = Annotated[np.ndarray, ArraySpec("uint8", ("H", "W", 3))]
DepthImage = Annotated[np.ndarray, ArraySpec("float32", ("H", "W"), finite=True)]
Intrinsics = Annotated[np.ndarray, ArraySpec("float64", (3, 3), finite=True)]
Pose = Annotated[np.ndarray, ArraySpec("float64", (4, 4), finite=True)]
Points = Annotated[np.ndarray, ArraySpec("float32", ("N", 3), finite=True)]
Colors = Annotated[np.ndarray, ArraySpec("uint8", ("N", 3))]
Features = Annotated[np.ndarray, ArraySpec("float32", ("N", "D"), finite=True)]
# Per-point vision features travel as IEEE half floats: half the bytes, ample precision.
PointFeatures = Annotated[np.ndarray, ArraySpec("float16", ("N", "D"), finite=True)]
Scalars = Annotated[np.ndarray, ArraySpec("float32", ("N",), finite=True)]
FeatureVector = Annotated[np.ndarray, ArraySpec("float32", ("D",), finite=True)]
JointVector = Annotated[np.ndarray, ArraySpec("float64", (NUM_HAND_JOINTS,), finite=True)]
Bytes1D = Annotated[np.ndarray, ArraySpec("uint8", ("N",))]
Mask = Annotated[np.ndarray, ArraySpec("bool", ("H", "W"))]

ROTATION_TOLERANCE = 1e-4  # max |R^T R - I| entry accepted for a rigid transform

# ---- scalar types: finite (every Part) and ranged -------------------------------------
MAX_TIMESTAMP_S = 1e10  # Unix seconds: up to the year 2286
MAX_DURATION_S = 86_400.0  # one day: a request's timing, a trial's hold time
MAX_ABS_ENERGY = 1e12  # optimisation energies are O(1)..O(1e3); this only refuses absurd ones
MAX_ABS_TABLE_Z_M = 10.0  # a support plane further than 10 m from the world origin is a mistake
# Cosines computed from float16/float32 features may pass +-1 by rounding.
COSINE_TOLERANCE = 1e-3

TimestampS = Annotated[
    float,
    Field(ge=0, le=MAX_TIMESTAMP_S, description=f"Unix time, seconds, 0 to {MAX_TIMESTAMP_S:g}"),
]
DurationS = Annotated[
    float, Field(ge=0, le=MAX_DURATION_S, description=f"seconds, 0 to {MAX_DURATION_S:g}")
]
UptimeS = Annotated[
    float, Field(ge=0, le=MAX_TIMESTAMP_S, description=f"seconds, 0 to {MAX_TIMESTAMP_S:g}")
]
Energy = Annotated[
    float,
    Field(
        ge=-MAX_ABS_ENERGY,
        le=MAX_ABS_ENERGY,
        description=f"optimisation energy, lower is better, within +-{MAX_ABS_ENERGY:g}",
    ),
]
TableZM = Annotated[
    float,
    Field(
        ge=-MAX_ABS_TABLE_Z_M,
        le=MAX_ABS_TABLE_Z_M,
        description=f"world z of the support plane, metres, within +-{MAX_ABS_TABLE_Z_M:g}",
    ),
]
Cosine = Annotated[
    float,
    Field(
        ge=-1 - COSINE_TOLERANCE,
        le=1 + COSINE_TOLERANCE,
        description=f"a cosine, -1 to 1 (+-{COSINE_TOLERANCE:g} for rounding)",
    ),
]
Tau = Annotated[float, Field(ge=-1, le=1, description="Eq. 2 threshold on a cosine, -1 to 1")]
Fraction = Annotated[float, Field(ge=0, le=1, description="a fraction, 0 to 1")]
VoxelM = Annotated[float, Field(gt=0, le=0.1, description="voxel edge, metres, over 0 to 0.1")]


def check_rigid(T: np.ndarray, name: str) -> np.ndarray:
    """A homogeneous rigid transform: orthonormal right-handed rotation, last row 0 0 0 1."""
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=ROTATION_TOLERANCE):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: rotation block is not orthonormal and right-handed")
    return T


class Part(BaseModel):
    """A building block of messages (not sent on its own)."""

    # allow_inf_nan=False: NaN and +-inf in any float field are a `bad_request` naming it.
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False)


class Message(Part):
    """A request or reply; the wire codec sends exactly these."""

    schema_version: int = SCHEMA_VERSION

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, value: int) -> int:
        if value != SCHEMA_VERSION:
            raise ValueError(
                f"schema_version {value} is not supported; this build speaks version "
                f"{SCHEMA_VERSION} (upgrade the older side)"
            )
        return value


# ---- parts ----------------------------------------------------------------------------
class Observation(Part):
    """One calibrated RGB-D view."""

    rgb: RGBImage
    depth_m: DepthImage  # metres along the optical axis; 0 where the sensor has no return
    K: Intrinsics  # pinhole intrinsics, pixels
    T_world_camera: Pose
    stamp_s: TimestampS | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Observation:
        if self.depth_m.shape != self.rgb.shape[:2]:
            raise ValueError(
                f"depth_m has shape {self.depth_m.shape} but rgb is {self.rgb.shape[:2]}"
            )
        if self.depth_m.size == 0:
            raise ValueError("the images are empty (0 pixels)")
        if (self.depth_m < 0).any():
            raise ValueError("depth_m has negative values; use 0 for missing depth")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or not np.allclose(self.K[2], [0, 0, 1]):
            raise ValueError("K must have positive focal lengths and last row [0, 0, 1]")
        check_rigid(self.T_world_camera, "T_world_camera")
        return self


class ObjectCloud(Part):
    """Points of one object in the world frame with per-point raw vision features."""

    points_world: Points
    normals_world: Points  # unit normals, (N, 3)
    colors_rgb: Colors
    features: PointFeatures  # raw (un-aligned) vision features, (N, D), unit norm

    @model_validator(mode="after")
    def _same_length(self) -> ObjectCloud:
        n = len(self.points_world)
        lengths = {len(self.normals_world), len(self.colors_rgb), len(self.features)}
        if lengths != {n}:
            raise ValueError(
                f"points_world has {n} rows but normals/colors/features have "
                f"{len(self.normals_world)}/{len(self.colors_rgb)}/{len(self.features)}"
            )
        if n == 0:
            raise ValueError("the cloud is empty (0 points)")
        return self


class FeatureField(Part):
    """A distilled feature field on an object cloud, ready for grasp optimisation.

    Aligned modes (`enhance`, `lensdff`) are rank one: the feature of point i is
    `scalars[i] * direction` (docs/method.md, "Rank-one fields"), so only the
    scalars (N,) and the direction (D,) travel. Mode `none` sends the raw features (N, D).
    """

    points_world: Points
    normals_world: Points
    scalars: Scalars | None = None
    direction: FeatureVector | None = None
    features: PointFeatures | None = None

    @model_validator(mode="after")
    def _one_form(self) -> FeatureField:
        n = len(self.points_world)
        if n == 0:
            raise ValueError("the field is empty (0 points)")
        if len(self.normals_world) != n:
            raise ValueError(
                f"points_world has {n} rows but normals_world has {len(self.normals_world)}"
            )
        rank_one = self.scalars is not None and self.direction is not None
        if rank_one == (self.features is not None) or (
            (self.scalars is None) != (self.direction is None)
        ):
            raise ValueError("give either scalars + direction (aligned) or features (raw)")
        rows = len(self.scalars) if self.scalars is not None else len(self.features)  # type: ignore[arg-type]
        if rows != n:
            raise ValueError(f"points_world has {n} rows but the features have {rows}")
        return self

    @property
    def feature_dim(self) -> int:
        if self.direction is not None:
            return int(self.direction.shape[0])
        assert self.features is not None
        return int(self.features.shape[1])


class Grasp(Part):
    """A hand grasp: palm pose, the pre-shape the hand starts in and the closing target."""

    primitive: Primitive
    T_world_palm: Pose
    joints_pre_rad: JointVector
    joints_target_rad: JointVector
    energy: Energy | None = None  # total optimisation energy (lower is better)
    energy_terms: dict[str, Energy] = Field(default_factory=dict)  # e.g. feat, norm, collision
    demo_id: str | None = None

    @model_validator(mode="after")
    def _rigid(self) -> Grasp:
        check_rigid(self.T_world_palm, "T_world_palm")
        return self


class SceneObject(Part):
    """One object resting in a scene."""

    name: str = Field(min_length=1, max_length=128)  # e.g. "mug"
    category: str = Field(min_length=1, max_length=128)
    seed: int = 0  # the generator's size/colour variation
    T_world_object: Pose
    mass_kg: float = Field(gt=0, le=100, description="kilograms, over 0 to 100")
    friction: float = Field(gt=0, le=10, description="Coulomb coefficient, over 0 to 10")

    @model_validator(mode="after")
    def _rigid(self) -> SceneObject:
        check_rigid(self.T_world_object, "T_world_object")
        return self


class Scene(Part):
    """A table with objects on it, deterministic for its seed."""

    scene_id: str = Field(min_length=1, max_length=128)
    seed: int
    table_height_m: float = Field(
        ge=0, le=2, description="world z of the table top, metres, 0 to 2"
    )
    objects: list[SceneObject] = Field(max_length=16)


class GraspResult(Part):
    """The outcome of one simulated grasp trial."""

    held_s: DurationS
    held_over_s: dict[str, bool]  # "0", "1", "2", "3" -> held longer than that many seconds
    contacts_at_gravity: int = Field(ge=0)
    pregrasp_penetration: bool  # into the table or another object, beyond the tolerance
    target_penetration: bool = False  # the pre-shape hand is inside the target itself
    # The 15 joints when gravity came on: where the fingers stopped on the object.
    joints_at_contact_rad: JointVector | None = None


class DemoSummary(Part):
    demo_id: str
    object_name: str
    prompt: str
    primitive: Primitive
    backend: str
    feature_dim: int
    num_points: int | None = None
    created_s: TimestampS
    # `lensdff tune demos`: of `validation_grasps` grasps planned with this demo on the
    # validation objects, `validation_held` held > 3 s; None until validated.
    validation_held: int | None = None
    validation_grasps: int | None = None


# ---- requests and replies ---------------------------------------------------------------
class HealthRequest(Message):
    """Empty: `{}`, or no payload at all."""


class Health(Message):
    service: str
    instance_id: str
    version: str
    status: Literal["ok", "degraded"]
    uptime_s: UptimeS
    pid: int
    prefix: str
    verbs: list[str]
    backends: dict[str, str]
    workers: int
    queue_depth: int  # requests in work or waiting
    queue_capacity: int  # beyond this, requests are refused as `busy`


MAX_PING_DELAY_S = 30.0


class PingRequest(Message):
    """Diagnostics: the service echoes `payload`, after `delay_s` (to test timeouts)."""

    payload: Bytes1D = Field(default_factory=lambda: np.zeros(0, np.uint8))
    delay_s: float = Field(
        default=0.0,
        ge=0.0,
        le=MAX_PING_DELAY_S,
        description=f"seconds, 0 to {MAX_PING_DELAY_S:g}",
    )


class PingReply(Message):
    service: str
    payload: Bytes1D


ErrorCode = Literal["bad_request", "not_found", "unavailable", "busy", "timeout", "internal"]


class ErrorReply(Message):
    """Sent with `reply_err`; the client raises the matching typed exception."""

    code: ErrorCode
    message: str
    service: str | None = None
    verb: str | None = None
    details: dict[str, Any] = Field(default_factory=dict)


class TextRequest(Message):
    prompts: list[Annotated[str, Field(min_length=1, max_length=512)]] = Field(
        min_length=1, max_length=256
    )


class TextFeatures(Message):
    backend: str
    features: Features  # (n_prompts, D), unit norm


Prompt = Annotated[str, Field(min_length=1, max_length=512)]
ObjectName = Annotated[str, Field(min_length=1, max_length=128)]
DemoId = Annotated[str, Field(min_length=1, max_length=128)]
Mode = Literal["none", "enhance", "lensdff"]
MODES: tuple[str, ...] = Mode.__args__  # type: ignore[attr-defined]
# How distill picks a demo: "language", the paper's (grasp feature vs the test prompt);
# "validated", by the demos' validation success first, then the paper's rule.
RetrievalRule = Literal["validated", "language"]
RETRIEVAL_RULES: tuple[str, ...] = RetrievalRule.__args__  # type: ignore[attr-defined]


# The voxel edge the pipeline downsamples object clouds to, demo views and test views alike:
# a full-resolution view of an object is ~20k points x D features; at 3 mm a few thousand.
CLOUD_VOXEL_M = 0.003


class PerceiveRequest(Message):
    """One RGB-D view and a prompt: find the prompted object, lift it to 3D with features."""

    observation: Observation
    prompt: Prompt
    voxel_m: VoxelM | None = None  # output cloud downsampling


class PerceiveReply(Message):
    backend: str
    cloud: ObjectCloud
    mask: Mask  # (H, W) the object's pixels in the view
    bbox_xyxy: tuple[int, int, int, int]
    language_feature: FeatureVector  # the prompt's text feature, (D,), unit norm
    score: Cosine  # cosine of the chosen cluster's pooled feature with the prompt
    candidate_scores: list[Cosine]  # every cluster's score, best first
    timings_s: dict[str, DurationS] = Field(default_factory=dict)


class DemoAddRequest(Message):
    """A demonstration, already perceived: one object cloud per view, and the expert grasp."""

    object_name: ObjectName
    prompt: Prompt
    primitive: Primitive
    backend: str  # the vision-language backend that made the clouds' features
    language_feature: FeatureVector  # the demo prompt's text feature, (D,)
    views: list[ObjectCloud] = Field(min_length=1, max_length=32)
    grasp: Grasp
    voxel_m: VoxelM | None = None


class DemoAddReply(Message):
    demo: DemoSummary


class DemoListRequest(Message):
    primitive: Primitive | None = None
    object_name: ObjectName | None = None


class DemoList(Message):
    demos: list[DemoSummary]


class DemoGetRequest(Message):
    demo_id: DemoId


class DemoGetReply(Message):
    demo: DemoSummary
    cloud: ObjectCloud  # the fused cloud with raw features
    language_feature: FeatureVector
    grasp: Grasp


class DemoDeleteRequest(Message):
    demo_id: DemoId


class DemoDeleteReply(Message):
    demo_id: str


# A demo's validation tally (`lensdff tune demos`) is at most this many grasps.
MAX_VALIDATION_GRASPS = 1_000_000


class DemoValidationRequest(Message):
    """Of `grasps` simulated grasps planned with the demo on validation objects, `held`
    held > 3 s (`lensdff tune demos`); replaces the demo's earlier tally."""

    demo_id: DemoId
    held: int = Field(ge=0, le=MAX_VALIDATION_GRASPS)
    grasps: int = Field(ge=1, le=MAX_VALIDATION_GRASPS)


class DemoValidationReply(Message):
    demo: DemoSummary


class TauRequest(Message):
    """Eq. 2's threshold of a vision-language backend in distill's store: read it
    (`tau` null) or set it (`lensdff tune tau`), from the next `field` request on."""

    backend: str = Field(min_length=1, max_length=512)
    tau: Tau | None = None


class TauReply(Message):
    backend: str  # the key the threshold is stored under (`clip` for every CLIP backend)
    tau: Tau
    tuned: bool  # set by `lensdff tune tau` (else the backend's configured default)


class FieldRequest(Message):
    """Retrieve a demo for a test object and align both fields to the test prompt."""

    primitive: Primitive
    backend: str
    test_views: list[ObjectCloud] = Field(min_length=1, max_length=32)  # fused if several
    test_language_feature: FeatureVector  # the test prompt's text feature, (D,)
    mode: Mode = "lensdff"
    demo_id: DemoId | None = None  # skip retrieval and use this demo
    # Retrieval rule (services/distill/domain.py `retrieve`); None: distill's configured one.
    retrieval: RetrievalRule | None = None
    voxel_m: VoxelM | None = None
    tau: Tau | None = None  # Eq. 2 threshold; None: configured
    # Retrieval skips demos of these objects (validation of tau on demo objects).
    exclude_objects: list[ObjectName] = Field(default_factory=list, max_length=64)
    # Ablation: use only the points of the demo's k-th recorded view (single-view demo;
    # 0: the first view that saw the object).
    demo_view: int | None = Field(default=None, ge=0, le=31)


class FieldReply(Message):
    demo: DemoSummary
    demo_grasp: Grasp
    demo_field: FeatureField
    test_field: FeatureField
    similarity: Cosine  # s = cos(demo prompt feature, test prompt feature), Eq. 2
    tau: Tau
    branch: Literal["own", "fused", "demo", "raw"]  # which language vectors were used
    retrieval_scores: dict[str, Cosine]  # demo id -> cosine with the test prompt
    # "validated" retrieval: demo id -> the estimated validation success it ranked by.
    retrieval_validated: dict[str, Fraction] = Field(default_factory=dict)
    timings_s: dict[str, DurationS] = Field(default_factory=dict)


class OptimizeRequest(Message):
    """Feature-matching grasp optimisation (paper, Sec. III-D) on given fields."""

    primitive: Primitive
    demo_field: FeatureField
    demo_grasp: Grasp
    test_field: FeatureField
    num_grasps: int = Field(default=10, ge=1, le=100)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    table_z_m: TableZM | None = None  # the support plane's height, for the collision term


class SampleRequest(Message):
    """The normal-based grasp sampler alone (the paper's "grasp sampler" baseline)."""

    primitive: Primitive
    points_world: Points
    normals_world: Points | None = None
    num_grasps: int = Field(default=10, ge=1, le=100)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    table_z_m: TableZM | None = None


class GraspRequest(Message):
    """The robot-facing call: views in order of preference, a prompt and a primitive."""

    prompt: Prompt
    primitive: Primitive
    observations: list[Observation] = Field(min_length=1, max_length=32)
    num_grasps: int = Field(default=10, ge=1, le=100)
    mode: Mode = "lensdff"
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    table_z_m: TableZM | None = None
    sampler_only: bool = False  # skip optimisation: the sampler baseline
    tau: Tau | None = None  # Eq. 2 threshold; None: configured
    demo_id: DemoId | None = None  # skip retrieval and use this demo (of this primitive)
    retrieval: RetrievalRule | None = None  # as FieldRequest
    exclude_objects: list[ObjectName] = Field(default_factory=list, max_length=64)
    # Ablations: perceive every view and fuse them (multi-view test) instead of the first
    # view that shows the object; the table/scene collision penalty on or off (None: the
    # planner's setting, on by default).
    fuse_views: bool = False
    collision: bool | None = None
    # Single-view demo ablation: the demo's k-th recorded view only (see FieldRequest).
    demo_view: int | None = Field(default=None, ge=0, le=31)


class GraspReply(Message):
    grasps: list[Grasp]  # best (lowest energy) first
    view_index: int | None = None  # which observation the object was found in
    demo_id: str | None = None
    similarity: Cosine | None = None
    timings_s: dict[str, DurationS] = Field(default_factory=dict)
    skipped_views: list[str] = Field(default_factory=list)  # why earlier views were passed


class SceneRequest(Message):
    """A table scene: `objects` by name (library categories or aliases), or random ones."""

    seed: int = Field(ge=0, le=2**31 - 1)
    objects: list[Annotated[str, Field(min_length=1, max_length=128)]] | None = Field(
        default=None, max_length=3
    )
    n_objects: int = Field(default=3, ge=1, le=3)


class SceneReply(Message):
    scene: Scene


class ObserveRequest(Message):
    """Render RGB-D views of a scene: 4 demo views around `target`, or the ordered test
    views (single view with fallback) toward `target` (or the middle of the table)."""

    scene: Scene
    view_set: Literal["demo", "test"] = "test"
    target: str | None = None
    width: int = Field(default=640, ge=16, le=1920)
    height: int = Field(default=480, ge=16, le=1080)
    depth_noise: bool = False
    noise_seed: int = Field(default=0, ge=0)


class ObserveReply(Message):
    observations: list[Observation]


class EvaluateRequest(Message):
    scene: Scene
    target: str = Field(min_length=1, max_length=128)  # the object the grasps are for
    grasps: list[Grasp] = Field(min_length=1, max_length=1000)


class EvaluateReply(Message):
    results: list[GraspResult]


# A picture's side, pixels (`render`; `lensdff render-grasp` takes the same range).
MIN_RENDER_SIDE = 16
MAX_RENDER_SIDE = 4096


class RenderRequest(Message):
    """A picture of the hand at `grasp` on `target` in `scene`, as the evaluator has it:
    with `settle`, after the trial's closing phase (gravity off, target pinned); the
    camera beside the approach and above. `with_hand` false: the same view without it."""

    scene: Scene
    target: ObjectName  # an object's name, or its category or alias if only one has it
    grasp: Grasp
    width: int = Field(default=640, ge=MIN_RENDER_SIDE, le=MAX_RENDER_SIDE)
    height: int = Field(default=480, ge=MIN_RENDER_SIDE, le=MAX_RENDER_SIDE)
    settle: bool = True
    with_hand: bool = True


class RenderReply(Message):
    rgb: RGBImage  # (height, width, 3)
    # Hand links touching the target when closing ended; None without `settle`.
    contacts: int | None = Field(default=None, ge=0)


def message_types() -> dict[str, type[Message]]:
    """Every top-level message by name (the codec's type tag)."""
    return {cls.__name__: cls for cls in _all_subclasses(Message)}


def part_types() -> dict[str, type[Part]]:
    return {cls.__name__: cls for cls in _all_subclasses(Part) if not issubclass(cls, Message)}


def _all_subclasses(cls: type[Part]) -> list[type[Any]]:
    found: list[type[Any]] = []
    for sub in cls.__subclasses__():
        found.append(sub)
        found.extend(_all_subclasses(sub))
    return found
