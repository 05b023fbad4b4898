"""The contract of every verb: which message it takes, which it returns, its payload limit.

Services register handlers against these contracts and the client looks them up, so a
caller needs no service code to know the types. A verb is listed here only once a service
really serves it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from types import MappingProxyType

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


@dataclass(frozen=True)
class VerbContract:
    name: str
    request: type[Message]
    reply: type[Message]
    summary: str
    max_payload_bytes: int  # default limit; LENSDFF_MAX_PAYLOAD overrides per verb
    # Answered on Zenoh's callback thread: only for verbs that never block (health).
    inline: bool = False


KiB = 1024
MiB = 1024 * KiB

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
    ),
    VerbContract(
        "evaluate",
        EvaluateRequest,
        EvaluateReply,
        "PyBullet grasp trials: time held, the >0/1/2/3 s buckets, contacts, penetration",
        max_payload_bytes=16 * MiB,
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
    ),
    VerbContract(
        "optimize",
        OptimizeRequest,
        GraspReply,
        "feature-matching grasp optimisation on given demo and test fields",
        max_payload_bytes=64 * MiB,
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
