"""The contract of every verb: which message it takes, which it returns, its payload limit,
its default deadline and the caps on the work one request may ask for.

Services register handlers against these contracts and the client looks them up, so a
caller needs no service code to know the types. A verb is listed here only once a service
really serves it. The bounds on a request's work live here, one source for the runtime
that enforces them and for docs/wire-format.md that lists them:

* `max_payload_bytes`: checked when the query arrives, before it takes a queue slot;
* `default_timeout_s`: the deadline of a request that names no `timeout_s`;
* `caps`: measures of the work asked for (trials, pixels, grasps), checked once the
  request is decoded and before its handler runs (`check_cost`);
* `PING_DELAY_CAP_S`: the longest `ping` delay a service grants unless its operator
  allows more (`LENSDFF_DEBUG_PING_DELAY_S`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from types import MappingProxyType
from typing import Any

from lensdff.shared.errors import BadRequestError
from lensdff.shared.keys import SERVICES
from lensdff.shared.messages import (
    DemoAddReply,
    DemoAddRequest,
    DemoDeleteReply,
    DemoDeleteRequest,
    DemoGetReply,
    DemoGetRequest,
    DemoList,
    DemoListRequest,
    DemoValidationReply,
    DemoValidationRequest,
    EvaluateReply,
    EvaluateRequest,
    FieldReply,
    FieldRequest,
    GraspReply,
    GraspRequest,
    Health,
    HealthRequest,
    Message,
    ObserveReply,
    ObserveRequest,
    OptimizeRequest,
    PerceiveReply,
    PerceiveRequest,
    PingReply,
    PingRequest,
    RenderReply,
    RenderRequest,
    SampleRequest,
    SceneReply,
    SceneRequest,
    TauReply,
    TauRequest,
    TextFeatures,
    TextRequest,
)

KiB = 1024
MiB = 1024 * KiB

# ---- bounds on one request's work ------------------------------------------------------
# The deadline of a request whose caller sent no timeout_s (plain JSON over the REST
# plugin, a bare zenoh get), unless its verb names another.
DEFAULT_TIMEOUT_S = 60.0
# `ping` delays above this are refused unless the service's LENSDFF_DEBUG_PING_DELAY_S
# allows more: a delay is for testing timeouts, and a long one only holds a worker.
PING_DELAY_CAP_S = 1.0
# Trials one `evaluate` may ask for: grasps x trials per grasp (the protocol runs one
# trial per grasp). A held trial simulates closing and the full hold, about 1 s of CPU.
EVALUATE_TRIALS_PER_GRASP = 1
MAX_EVALUATE_TRIALS = 256
# Pixels of the views one request renders or carries: eight 1280 x 720 frames. An
# observation is 7 bytes a pixel (RGB + float32 depth), so the views `observe` returns at
# this cap (~52 MB) still fit in the 64 MiB payload of the `grasp` request that carries them.
MAX_VIEW_PIXELS = 8 * 1280 * 720
# Pixels of the single view one `perceive` takes: the largest view `observe` renders.
MAX_PERCEIVE_PIXELS = 1920 * 1080
# Grasps one `grasp` request may ask the planner to optimise and rank.
MAX_GRASPS_PER_REQUEST = 64
# The views `observe` renders per view set: `demo_views`' default count and
# `VIEWS.test_views_deg` in shared/sim (not imported here: that package loads PyBullet;
# tests/shared/test_deadline.py checks the two agree).
OBSERVE_VIEWS = MappingProxyType({"demo": 4, "test": 6})


@dataclass(frozen=True)
class CostCap:
    """An upper bound on one measure of the work a request asks for."""

    unit: str  # what is counted: "trials", "pixels", "grasps"
    formula: str  # how, for the refusal: "grasps x 1 trial per grasp"
    limit: int
    limit_name: str  # the constant above that holds `limit`, named in the refusal
    measure: Callable[[Any], int]  # the decoded request -> its count of `unit`


@dataclass(frozen=True)
class VerbContract:
    name: str
    request: type[Message]
    reply: type[Message]
    summary: str
    max_payload_bytes: int  # default limit; LENSDFF_MAX_PAYLOAD overrides per verb
    # Answered on Zenoh's callback thread: only for verbs that never block (health).
    inline: bool = False
    # The deadline when the caller names none (seconds from arrival).
    default_timeout_s: float = DEFAULT_TIMEOUT_S
    caps: tuple[CostCap, ...] = ()


def check_cost(service: str, verb: VerbContract, request: Any) -> None:
    """Refuse (`bad_request` naming the limit) a request that asks for more than a cap."""
    for cap in verb.caps:
        cost = cap.measure(request)
        if cost > cap.limit:
            raise BadRequestError(
                f"this {service}/{verb.name} request asks for {cost:,} {cap.unit} "
                f"({cap.formula}), over the limit of {cap.limit:,} {cap.unit} per request "
                f"({cap.limit_name}); split it into several requests",
                details={"unit": cap.unit, "cost": cost, "limit": cap.limit},
            )


def _pixels(observation: Any) -> int:
    return int(observation.depth_m.shape[0]) * int(observation.depth_m.shape[1])


EVALUATE_TRIALS = CostCap(
    "trials",
    f"grasps x {EVALUATE_TRIALS_PER_GRASP} trial per grasp",
    MAX_EVALUATE_TRIALS,
    "MAX_EVALUATE_TRIALS",
    lambda request: len(request.grasps) * EVALUATE_TRIALS_PER_GRASP,
)
OBSERVE_PIXELS = CostCap(
    "pixels",
    "views x width x height",
    MAX_VIEW_PIXELS,
    "MAX_VIEW_PIXELS",
    lambda request: OBSERVE_VIEWS[request.view_set] * request.width * request.height,
)
PERCEIVE_PIXELS = CostCap(
    "pixels",
    "1 view x width x height",
    MAX_PERCEIVE_PIXELS,
    "MAX_PERCEIVE_PIXELS",
    lambda request: _pixels(request.observation),
)
GRASP_PIXELS = CostCap(
    "pixels",
    "observations x width x height",
    MAX_VIEW_PIXELS,
    "MAX_VIEW_PIXELS",
    lambda request: sum(_pixels(o) for o in request.observations),
)
GRASP_COUNT = CostCap(
    "grasps",
    "num_grasps",
    MAX_GRASPS_PER_REQUEST,
    "MAX_GRASPS_PER_REQUEST",
    lambda request: request.num_grasps,
)

COMMON_VERBS: tuple[VerbContract, ...] = (
    VerbContract(
        "health",
        HealthRequest,
        Health,
        "status, version, uptime, backends and queue depth (plain JSON; works with curl)",
        max_payload_bytes=64 * KiB,
        inline=True,
    ),
    VerbContract(
        "ping",
        PingRequest,
        PingReply,
        "echo a payload, optionally after a delay: measures the link, tests timeouts",
        max_payload_bytes=64 * MiB,
        default_timeout_s=10.0,
    ),
)

# Service-specific verbs are added here as the services gain them.
SERVICE_VERBS: dict[str, tuple[VerbContract, ...]] = {service: () for service in SERVICES}
SERVICE_VERBS["evaluator"] = (
    VerbContract(
        "scene",
        SceneRequest,
        SceneReply,
        "a table with 1-3 named (or random) objects settled in stable poses, for a seed",
        max_payload_bytes=64 * KiB,
    ),
    VerbContract(
        "observe",
        ObserveRequest,
        ObserveReply,
        "rendered RGB-D views of a scene: demo views around a target, or the test views",
        max_payload_bytes=1 * MiB,
        default_timeout_s=120.0,
        caps=(OBSERVE_PIXELS,),
    ),
    VerbContract(
        "evaluate",
        EvaluateRequest,
        EvaluateReply,
        "PyBullet grasp trials: time held, the >0/1/2/3 s buckets, contacts, penetration",
        max_payload_bytes=16 * MiB,
        # MAX_EVALUATE_TRIALS held trials on one trial worker, with room to spare.
        default_timeout_s=600.0,
        caps=(EVALUATE_TRIALS,),
    ),
    VerbContract(
        "render",
        RenderRequest,
        RenderReply,
        "a picture (RGB) of the hand at a grasp on a scene's object, fingers closed",
        max_payload_bytes=1 * MiB,
    ),
)


SERVICE_VERBS["perception"] = (
    VerbContract(
        "embed_text",
        TextRequest,
        TextFeatures,
        "prompts -> unit language features (n, D) (plain JSON request; works with curl)",
        max_payload_bytes=256 * KiB,
    ),
    VerbContract(
        "perceive",
        PerceiveRequest,
        PerceiveReply,
        "one RGB-D view + prompt -> the object's points, normals, colours, features, mask",
        max_payload_bytes=32 * MiB,
        caps=(PERCEIVE_PIXELS,),
    ),
)
SERVICE_VERBS["distill"] = (
    VerbContract(
        "demos/add",
        DemoAddRequest,
        DemoAddReply,
        "store a demonstration (perceived views + prompt + primitive + expert grasp)",
        max_payload_bytes=64 * MiB,
    ),
    VerbContract(
        "demos/list",
        DemoListRequest,
        DemoList,
        "stored demos, optionally filtered by primitive or object (plain JSON)",
        max_payload_bytes=64 * KiB,
    ),
    VerbContract(
        "demos/get",
        DemoGetRequest,
        DemoGetReply,
        "one stored demo: fused cloud with raw features, prompt feature, grasp",
        max_payload_bytes=64 * KiB,
    ),
    VerbContract(
        "demos/delete",
        DemoDeleteRequest,
        DemoDeleteReply,
        "remove a stored demo (plain JSON)",
        max_payload_bytes=64 * KiB,
    ),
    VerbContract(
        "demos/validation",
        DemoValidationRequest,
        DemoValidationReply,
        "set a demo's validation tally: held of grasps (plain JSON; `lensdff tune demos`)",
        max_payload_bytes=64 * KiB,
    ),
    VerbContract(
        "tau",
        TauRequest,
        TauReply,
        "read or set a backend's Eq. 2 threshold (plain JSON; `lensdff tune tau`)",
        max_payload_bytes=64 * KiB,
    ),
    VerbContract(
        "field",
        FieldRequest,
        FieldReply,
        "retrieve a demo for a test cloud + prompt and align both fields (Eq. 1-3)",
        max_payload_bytes=64 * MiB,
    ),
)
SERVICE_VERBS["planner"] = (
    VerbContract(
        "grasp",
        GraspRequest,
        GraspReply,
        "views + prompt + primitive -> ranked grasps (calls perception and distill)",
        max_payload_bytes=64 * MiB,
        default_timeout_s=300.0,
        caps=(GRASP_PIXELS, GRASP_COUNT),
    ),
    VerbContract(
        "optimize",
        OptimizeRequest,
        GraspReply,
        "feature-matching grasp optimisation on given demo and test fields",
        max_payload_bytes=64 * MiB,
        default_timeout_s=300.0,
    ),
    VerbContract(
        "sample",
        SampleRequest,
        GraspReply,
        "the normal-based grasp sampler alone (the paper's sampler baseline)",
        max_payload_bytes=16 * MiB,
    ),
)


@cache  # every request looks its verb up; the table never changes
def contracts(service: str) -> MappingProxyType[str, VerbContract]:
    if service not in SERVICE_VERBS:
        raise KeyError(f"unknown service {service!r}; services are {', '.join(SERVICES)}")
    return MappingProxyType({verb.name: verb for verb in (*COMMON_VERBS, *SERVICE_VERBS[service])})


def contract(service: str, verb: str) -> VerbContract:
    table = contracts(service)
    if verb not in table:
        raise KeyError(f"{service} has no verb {verb!r}; it serves {', '.join(sorted(table))}")
    return table[verb]
