"""Property-based fuzzing of every verb of every service over the live stack.

Each case is a payload built with the wire codec from a generated message (tests/
strategies.py) and then, most of the time, damaged: truncated, bytes flipped, a wrong
type tag, a valid frame of another message, a header leaf replaced by an adversarial
value (wrong type, huge or negative numbers, NaN/inf, unicode, empty lists, deep nesting),
an array table entry broken (dtype, shape, offset, length), NaN/inf array data, a scalar
leaf replaced by a hostile scalar (`strategies.hostile_scalars`: NaN/inf, huge, wrong
type), a float field of the request type set to NaN/inf or a huge value (both: NaN/inf
or huge where a float goes must be a `bad_request`), or an oversize payload.
Every answer must be a valid reply or a typed `bad_request`/`not_found`, within the
timeout; afterwards every service still runs (same pid) and answers health.

Generated requests of five verbs never get past validation (`demos/add`, `field`,
`evaluate`, evaluator `observe` and `render`: random backends, scenes, objects, demo ids,
joints), so for these
most cases start instead from a real request, perturbed (`NEAR_VALID`; outcome names
"near:..."): the backend the live perception reports, clouds it perceived, prompt
features it embedded, the evaluator's scenes, demos the fixture stored, in-limit joints
and palm poses near the object. Most of those are sent undamaged, so the code behind
validation runs: each of these verbs must get some `ok` replies, and every ok reply to an
undamaged request must fit the request (`check_reply`).

LENSDFF_FUZZ_CASES sets the total number of cases, split evenly over the verbs and then
over the seeds (default 210: 10 per verb, 4, 3 and 3 per seed, 240 cases);
`benchmarks/fuzz.py` runs >= 2000. LENSDFF_FUZZ_REPORT names a JSON file for the
outcome counts and seeds.

Seeds: each verb runs its cases once per seed, `FIXED_SEEDS` (the same cases every run)
and one seed drawn at random for this run. A failure names its seed in the assertion
message; LENSDFF_FUZZ_SEED=<n>[,<n>...] runs those seeds alone, to replay it.
"""

from __future__ import annotations

import json
import math
import os
import random
import struct
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import make_stack
from grasps import can_wrap
from hypothesis import HealthCheck, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from lensdff.app.stack import LocalStack
from lensdff.shared import codec
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.errors import LensdffError, NotFoundError
from lensdff.shared.keys import SERVICES
from lensdff.shared.verbs import VerbContract, contracts
from strategies import (
    MESSAGES,
    float_paths,
    grasps,
    hostile_scalars,
    huge_floats,
    names,
    non_finite_floats,
    observations,
    primitives,
    prompts,
    rotations,
    sample_requests,
    scalar_kind,
)

pytestmark = pytest.mark.slow


@dataclass(frozen=True)
class FuzzConfig:
    total_cases: int = int(os.environ.get("LENSDFF_FUZZ_CASES", "210"))
    timeout_s: float = 30.0  # an answer later than this is a hang
    small_limit_bytes: int = 16 * 1024  # the payload limit given to one verb per service
    accepted_errors: tuple[str, ...] = ("bad_request", "not_found")


CONFIG = FuzzConfig()
# One verb per service runs with a small configured limit (LENSDFF_MAX_PAYLOAD).
SMALL_LIMIT_VERBS = {
    "perception": "embed_text",
    "distill": "demos/list",
    "planner": "sample",
    "evaluator": "scene",
}
VERBS: list[tuple[str, VerbContract]] = [
    (service, verb) for service in SERVICES for verb in contracts(service).values()
]
FIXED_SEEDS = (0, 1)  # CI runs these every time, beside one random seed


def fuzz_seeds(text: str | None = os.environ.get("LENSDFF_FUZZ_SEED")) -> tuple[int, ...]:
    """LENSDFF_FUZZ_SEED's seeds (comma-separated ints), else FIXED_SEEDS and a random one."""
    if text:
        return tuple(int(part) for part in text.split(","))
    return (*FIXED_SEEDS, random.SystemRandom().randrange(2**32))


SEEDS = fuzz_seeds()
CASES_PER_VERB = max(1, math.ceil(CONFIG.total_cases / len(VERBS)))


def cases_of_seed(index: int) -> int:
    """The verb's cases split over the seeds (10 over 3: 4, 3, 3), at least 1 each."""
    share, extra = divmod(CASES_PER_VERB, len(SEEDS))
    return max(1, share + (index < extra))


# Valid requests must stay cheap enough to answer within the timeout: small renders,
# few grasps, short ping delays. Damaged ones come from the same messages.
REQUESTS: dict[type[m.Message], st.SearchStrategy[Any]] = {
    **MESSAGES,
    m.PingRequest: st.builds(
        m.PingRequest,
        payload=hnp.arrays(np.uint8, st.integers(0, 4096)),
        delay_s=st.floats(0, 0.05),
    ),
    m.ObserveRequest: st.builds(
        m.ObserveRequest,
        scene=MESSAGES[m.SceneReply].map(lambda reply: reply.scene),
        view_set=st.sampled_from(["demo", "test"]),
        target=st.none() | st.sampled_from(["soup can", "mug", "plum", "nothing"]),
        width=st.integers(16, 64),
        height=st.integers(16, 64),
    ),
    m.EvaluateRequest: st.builds(
        m.EvaluateRequest,
        scene=MESSAGES[m.SceneReply].map(lambda reply: reply.scene),
        target=st.sampled_from(["soup can", "mug", "x"]),
        grasps=st.lists(grasps(), min_size=1, max_size=2),
    ),
    m.RenderRequest: st.builds(
        m.RenderRequest,
        scene=MESSAGES[m.SceneReply].map(lambda reply: reply.scene),
        target=st.sampled_from(["soup can", "mug", "x"]),
        grasp=grasps(),
        width=st.integers(16, 64),
        height=st.integers(16, 64),
        settle=st.booleans(),
        with_hand=st.booleans(),
    ),
    m.SampleRequest: sample_requests().map(
        lambda r: r.model_copy(update={"num_grasps": min(r.num_grasps, 16)})
    ),
    m.OptimizeRequest: MESSAGES[m.OptimizeRequest].map(
        lambda r: r.model_copy(update={"num_grasps": min(r.num_grasps, 4)})
    ),
    m.GraspRequest: st.builds(
        m.GraspRequest,
        prompt=st.text(min_size=1, max_size=60),
        primitive=st.sampled_from(m.PRIMITIVES),
        observations=st.lists(observations(max_side=4), min_size=1, max_size=2),
        num_grasps=st.integers(1, 4),
    ),
}
OTHER_MESSAGES = [m.PingRequest, m.TextRequest, m.DemoGetRequest, m.SceneRequest, m.Health]

ADVERSARIAL_VALUES: list[Any] = [
    None,
    True,
    -1,
    0,
    2**63,
    10**40,
    -(10**40),
    1e308,
    -1e308,
    float("nan"),
    float("inf"),
    float("-inf"),
    "",
    "x" * 20_000,
    "\u202e\u200b\u0000 💥 ﷽",
    "\ud800",  # a lone surrogate: valid JSON escape, not encodable as UTF-8
    [],
    {},
    [[]] * 200,
    {"$array": 999},
    {"$array": -1},
    {"$array": "0"},
    json.loads("[" * 500 + "]" * 500),
]
_PREFIX = struct.Struct("<4sHHI")


def split_frame(frame: bytes) -> tuple[dict[str, Any], bytes]:
    """A frame -> (header dict, data section); the layout of docs/wire-format.md."""
    _, _, _, header_len = _PREFIX.unpack_from(frame)
    header = json.loads(frame[_PREFIX.size : _PREFIX.size + header_len])
    start = _PREFIX.size + header_len
    return header, frame[start + (-start) % 8 :]


def join_frame(header: dict[str, Any], data: bytes) -> bytes:
    text = json.dumps(header, separators=(",", ":")).encode()  # NaN/inf allowed: hostile
    prefix = _PREFIX.pack(codec.MAGIC, codec.FRAME_VERSION, 0, len(text))
    return prefix + text + bytes((-(len(prefix) + len(text))) % 8) + data


def leaves(value: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Paths to every node under a JSON value (containers included, the root excluded)."""
    if path:
        yield path
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaves(item, (*path, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from leaves(item, (*path, index))


def _leaf_type(leaf: Any) -> str | None:
    """'float', 'int' or 'null' for a scalar JSON leaf a number could stand in; else None."""
    if leaf is None:
        return "null"
    if isinstance(leaf, bool) or not isinstance(leaf, (int, float)):
        return None
    return "float" if isinstance(leaf, float) else "int"


def fits(body: Any, path: tuple[Any, ...]) -> bool:
    """Whether `put` can place a value at `path`: each step but the last is there."""
    for step in path[:-1]:
        if isinstance(step, int):
            if not isinstance(body, list) or len(body) <= step:
                return False
        elif not isinstance(body, dict) or body.get(step) is None:
            return False
        body = body[step]
    return (
        isinstance(body, list) and len(body) > path[-1]
        if isinstance(path[-1], int)
        else (isinstance(body, dict))
    )


def put(body: Any, path: tuple[Any, ...], value: Any) -> Any:
    """A copy of `body` with `value` at `path` (the last key added if missing)."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(body, dict):
        return {**body, head: put(body.get(head), rest, value)}
    return [put(item, rest, value) if i == head else item for i, item in enumerate(body)]


def value_at(value: Any, path: tuple[Any, ...]) -> Any:
    for step in path:
        value = value[step]
    return value


def replaced(value: Any, path: tuple[Any, ...], new: Any) -> Any:
    if not path:
        return new
    head, *rest = path
    if isinstance(value, dict):
        return {k: (replaced(v, tuple(rest), new) if k == head else v) for k, v in value.items()}
    return [replaced(v, tuple(rest), new) if i == head else v for i, v in enumerate(value)]


MUTATIONS = (
    "valid",
    "truncate",
    "flip_bytes",
    "wrong_type_tag",
    "other_message",
    "body_leaf",
    "array_entry",
    "nan_data",
    "huge_data",
    "plain_json_leaf",
    "scalar_leaf",
    "float_field",
    "random_bytes",
    "oversize",
)


# ---- near-valid requests: real ones, perturbed ----------------------------------------
# The five verbs whose generated requests never pass validation get requests built from
# what the live stack really accepts (`Live`, gathered once by the `live` fixture). The
# simplest draw of every choice below is the accepted one (hypothesis tries it first);
# the other choices refuse or strain the request on purpose.
DEMO_OBJECT = "soup can"  # scenes[0] holds it alone; tests/grasps.py wraps it
LIVE_PROMPTS = ("the soup can", "a red soup can", "a mug", "the plum")
DEMO_PRIMITIVES = ("cylindrical", "pinch")  # the fixture stores one demo of each
NEAR_MAX_POINTS = 400  # per perturbed view: keeps payloads ~0.3 MB and answers quick


@dataclass(frozen=True)
class Live:
    backend: str  # the vision-language backend the live perception reports
    feature_dim: int
    scenes: tuple[m.Scene, ...]  # scenes[0]: the demo object alone; scenes[1]: three objects
    clouds: tuple[m.ObjectCloud, ...]  # the demo object as perception saw it in demo views
    prompt_features: np.ndarray  # (len(LIVE_PROMPTS), D) text features of LIVE_PROMPTS
    demos: tuple[m.DemoSummary, ...]  # stored by the fixture, one per DEMO_PRIMITIVES
    joint_lower_rad: np.ndarray  # the hand's joint limits, (15,)
    joint_upper_rad: np.ndarray


def rare(draw: st.DrawFn, one_in: int) -> bool:
    """True about once in `one_in` draws; False for the simplest draw."""
    return draw(st.integers(0, one_in - 1)) == one_in - 1


def rng_of(draw: st.DrawFn) -> np.random.Generator:
    """Bulk random data comes from a drawn seed: cheap, and reproducible with the case."""
    return np.random.default_rng(draw(st.integers(0, 2**32 - 1)))


def unit_rows(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-6)


@st.composite
def near_clouds(draw: st.DrawFn, live: Live, offset: np.ndarray) -> m.ObjectCloud:
    """A perceived cloud: some of its points, jittered, moved by `offset`, features real,
    noisy, random, scaled or zero, normals noisy or flipped."""
    base = draw(st.sampled_from(live.clouds))
    rng = rng_of(draw)
    n = len(base.points_world)
    size = min(n, draw(st.integers(1, NEAR_MAX_POINTS)) if rare(draw, 3) else NEAR_MAX_POINTS)
    keep = np.sort(rng.choice(n, size=size, replace=False))
    jitter = draw(st.sampled_from([0.0, 0.0005, 0.002, 0.01]))
    points = base.points_world[keep] + offset + rng.normal(0.0, jitter, (size, 3))
    normals = base.normals_world[keep].astype(np.float64)
    normal_kind = draw(st.sampled_from(["real", "noisy", "flipped"]))
    if normal_kind == "noisy":
        normals = unit_rows(normals + rng.normal(0.0, 0.3, normals.shape))
    elif normal_kind == "flipped":
        normals = -normals
    features = base.features[keep].astype(np.float32)
    feature_kind = draw(st.sampled_from(["real", "noisy", "random", "scaled", "zero"]))
    if feature_kind == "noisy":
        features = unit_rows(features + rng.normal(0.0, 0.05, features.shape))
    elif feature_kind == "random":
        features = unit_rows(rng.normal(size=features.shape))
    elif feature_kind == "scaled":
        features = features * rng.uniform(0.01, 100.0)
    elif feature_kind == "zero":
        features = np.zeros_like(features)
    colors = base.colors_rgb[keep]
    if draw(st.booleans()):
        colors = rng.integers(0, 256, (size, 3), dtype=np.uint8)
    return m.ObjectCloud(
        points_world=points.astype(np.float32),
        normals_world=normals.astype(np.float32),
        colors_rgb=colors,
        features=features.astype(np.float16),
    )


@st.composite
def near_language(draw: st.DrawFn, live: Live) -> np.ndarray:
    """A prompt feature: a real one, noisy, or a random unit vector of the live dimension."""
    rng = rng_of(draw)
    kind = draw(st.sampled_from(["real", "noisy", "random"]))
    if kind == "random":
        return unit_rows(rng.normal(size=live.feature_dim)).astype(np.float32)
    feature = live.prompt_features[draw(st.integers(0, len(LIVE_PROMPTS) - 1))]
    if kind == "noisy":
        feature = unit_rows(feature + rng.normal(0.0, 0.1, feature.shape))
    return np.asarray(feature, np.float32)


offsets = st.sampled_from([(0.0, 0.0, 0.0), (0.25, -0.1, 0.0), (0.0, 0.0, 0.3)]).map(np.array)


@st.composite
def near_grasps(
    draw: st.DrawFn, live: Live, scene: m.Scene, target: str, primitive: str | None = None
) -> m.Grasp:
    """The hand-built can wrap moved a little, or a random palm pose 3-15 cm from the
    target with random joints within the hand's limits."""
    rng = rng_of(draw)
    item = next((o for o in scene.objects if o.name == target), scene.objects[0])
    if scene.objects[0].name == DEMO_OBJECT and not draw(st.booleans()):
        offset = rng.uniform(-0.03, 0.03, 3) * draw(st.sampled_from([0.0, 1.0]))
        grasp = can_wrap(scene, offset_world=offset)
    else:
        T_world_palm = np.eye(4)
        T_world_palm[:3, :3] = draw(rotations())
        direction = unit_rows(rng.normal(size=3))
        centre = item.T_world_object[:3, 3] + np.array([0.0, 0.0, 0.05])
        T_world_palm[:3, 3] = centre + direction * rng.uniform(0.03, 0.15)
        low, high = live.joint_lower_rad, live.joint_upper_rad
        pre = (
            rng.uniform(low, high)
            if draw(st.booleans())
            else np.zeros(m.NUM_HAND_JOINTS).clip(low, high)
        )
        grasp = m.Grasp(
            primitive=draw(primitives),
            T_world_palm=T_world_palm,
            joints_pre_rad=pre,
            joints_target_rad=rng.uniform(low, high),
        )
    if primitive is not None:
        grasp = grasp.model_copy(update={"primitive": primitive})
    return grasp


@st.composite
def near_scenes(draw: st.DrawFn, live: Live) -> m.Scene:
    """A real scene; or its objects moved and turned a little, its ids or its physics
    changed, its table raised (the objects then sink into it)."""
    scene = draw(st.sampled_from(live.scenes))
    rng = rng_of(draw)
    kind = draw(st.sampled_from(["real", "moved", "renamed", "physics", "table"]))
    if kind == "moved":
        objects = []
        for item in scene.objects:
            T = item.T_world_object.copy()
            yaw = rng.uniform(-0.3, 0.3)
            c, s = math.cos(yaw), math.sin(yaw)
            T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ T[:3, :3]
            T[:3, 3] += rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.02])
            objects.append(item.model_copy(update={"T_world_object": T}))
        return scene.model_copy(update={"objects": objects})
    if kind == "renamed":
        return scene.model_copy(
            update={"scene_id": draw(names), "seed": draw(st.integers(0, 2**31))}
        )
    if kind == "physics":
        objects = [
            item.model_copy(
                update={
                    "mass_kg": draw(st.floats(0.001, 100)),
                    "friction": draw(st.floats(0.01, 10)),
                    "seed": draw(st.integers(0, 2**31)),
                }
            )
            for item in scene.objects
        ]
        return scene.model_copy(update={"objects": objects})
    if kind == "table":
        return scene.model_copy(update={"table_height_m": draw(st.floats(0, 0.1))})
    return scene


@st.composite
def near_demo_adds(draw: st.DrawFn, live: Live) -> m.DemoAddRequest:
    primitive = draw(st.sampled_from(m.PRIMITIVES))
    offset = draw(offsets)
    grasp = draw(near_grasps(live, live.scenes[0], DEMO_OBJECT, primitive))
    T_world_palm = grasp.T_world_palm.copy()
    T_world_palm[:3, 3] += offset  # the views are moved by it too
    grasp = grasp.model_copy(update={"T_world_palm": T_world_palm})
    if rare(draw, 8):
        grasp = grasp.model_copy(update={"primitive": draw(primitives)})  # may disagree
    return m.DemoAddRequest(
        object_name=DEMO_OBJECT if not rare(draw, 4) else draw(names),
        prompt=draw(st.sampled_from(LIVE_PROMPTS) | prompts),
        primitive=primitive,
        backend=live.backend if not rare(draw, 16) else draw(names),
        language_feature=draw(near_language(live)),
        views=draw(st.lists(near_clouds(live, offset), min_size=1, max_size=3)),
        grasp=grasp,
        voxel_m=draw(st.none() | st.floats(0.001, 0.1)),
    )


@st.composite
def near_fields(draw: st.DrawFn, live: Live) -> m.FieldRequest:
    demo = draw(st.sampled_from(live.demos))
    offset = draw(offsets)
    return m.FieldRequest(
        primitive=demo.primitive if not rare(draw, 8) else draw(primitives),
        backend=live.backend if not rare(draw, 16) else draw(names),
        test_views=draw(st.lists(near_clouds(live, offset), min_size=1, max_size=2)),
        test_language_feature=draw(near_language(live)),
        mode=draw(st.sampled_from(("lensdff", "enhance", "none"))),
        demo_id=draw(st.sampled_from([None, demo.demo_id])) if not rare(draw, 8) else draw(names),
        retrieval=draw(st.none() | st.sampled_from(m.RETRIEVAL_RULES)),
        voxel_m=draw(st.none() | st.floats(0.001, 0.1)),
        tau=draw(st.none() | st.floats(-1, 1)),
        exclude_objects=[draw(st.sampled_from([DEMO_OBJECT, "plum"]))] if rare(draw, 8) else [],
        demo_view=None if not rare(draw, 8) else draw(st.integers(0, 3)),
    )


@st.composite
def near_evaluates(draw: st.DrawFn, live: Live) -> m.EvaluateRequest:
    scene = draw(near_scenes(live))
    in_scene = [item.name for item in scene.objects]
    target = draw(st.sampled_from(in_scene)) if not rare(draw, 8) else draw(names)
    return m.EvaluateRequest(
        scene=scene,
        target=target,
        grasps=draw(st.lists(near_grasps(live, scene, target), min_size=1, max_size=2)),
    )


@st.composite
def near_observes(draw: st.DrawFn, live: Live) -> m.ObserveRequest:
    scene = draw(near_scenes(live))
    in_scene = [item.name for item in scene.objects]
    view_set = draw(st.sampled_from(["demo", "test"]))
    target = draw(st.sampled_from(in_scene)) if not rare(draw, 8) else None
    if rare(draw, 16):
        target = draw(names)
    return m.ObserveRequest(
        scene=scene,
        view_set=view_set,
        target=target,
        width=draw(st.integers(16, 64)),
        height=draw(st.integers(16, 64)),
        depth_noise=draw(st.booleans()),
        noise_seed=draw(st.integers(0, 2**31)),
    )


@st.composite
def near_renders(draw: st.DrawFn, live: Live) -> m.RenderRequest:
    scene = draw(near_scenes(live))
    in_scene = [item.name for item in scene.objects]
    target = draw(st.sampled_from(in_scene)) if not rare(draw, 8) else draw(names)
    return m.RenderRequest(
        scene=scene,
        target=target,
        grasp=draw(near_grasps(live, scene, target)),
        width=draw(st.integers(16, 64)),
        height=draw(st.integers(16, 64)),
        settle=draw(st.booleans()),
        with_hand=draw(st.booleans()),
    )


NEAR_VALID: dict[str, Any] = {  # "service/verb" -> (Live -> strategy of requests)
    "distill/demos/add": near_demo_adds,
    "distill/field": near_fields,
    "evaluator/evaluate": near_evaluates,
    "evaluator/observe": near_observes,
    "evaluator/render": near_renders,
}


def check_reply(request: m.Message, reply: m.Message) -> None:
    """An ok reply to an undamaged request of the five verbs fits the request."""
    if isinstance(request, m.DemoAddRequest):
        assert isinstance(reply, m.DemoAddReply)
        demo = reply.demo
        assert (demo.backend, demo.primitive, demo.object_name) == (
            request.backend,
            request.primitive,
            request.object_name,
        )
        assert demo.feature_dim == request.language_feature.shape[0]
        assert demo.num_points is None or demo.num_points >= 1
    elif isinstance(request, m.FieldRequest):
        assert isinstance(reply, m.FieldReply)
        assert (reply.demo.backend, reply.demo.primitive) == (request.backend, request.primitive)
        if request.demo_id is not None:
            assert reply.demo.demo_id == request.demo_id
        else:
            assert reply.demo.object_name not in request.exclude_objects
        assert math.isfinite(reply.similarity) and -1.0 - 1e-5 <= reply.similarity <= 1.0 + 1e-5
        if request.tau is not None:
            assert reply.tau == pytest.approx(request.tau)
        for field in (reply.demo_field, reply.test_field):
            assert len(field.points_world) >= 1
            for array in (field.points_world, field.scalars, field.direction, field.features):
                assert array is None or np.all(np.isfinite(array))
    elif isinstance(request, m.EvaluateRequest):
        assert isinstance(reply, m.EvaluateReply)
        assert len(reply.results) == len(request.grasps)
    elif isinstance(request, m.ObserveRequest):
        assert isinstance(reply, m.ObserveReply) and len(reply.observations) >= 1
        for observation in reply.observations:
            assert observation.rgb.shape == (request.height, request.width, 3)
    elif isinstance(request, m.RenderRequest):
        assert isinstance(reply, m.RenderReply)
        assert reply.rgb.shape == (request.height, request.width, 3)
        assert (reply.contacts is not None) == request.settle


@st.composite
def payloads(
    draw: st.DrawFn,
    service: str,
    verb: VerbContract,
    near: st.SearchStrategy[m.Message] | None = None,
) -> tuple[str, bytes, m.Message]:
    """(mutation name, payload, the request before damage) for one case of `service/verb`.

    With `near` (a near-valid request strategy), three cases in four start from it, and
    half of those are sent undamaged; their mutation names start with "near:". The
    simplest draw, which hypothesis tries first whatever the seed, is then the undamaged
    simplest near-valid request: an accepted one, so every seed's run reaches the code
    behind validation."""
    if near is not None and draw(st.integers(0, 3)) < 3:
        message = draw(near)
        mutation = draw(st.sampled_from(MUTATIONS)) if draw(st.booleans()) else "valid"
        mutation, payload = damage(draw, service, verb, mutation, message)
        return f"near:{mutation}", payload, message
    mutation = draw(st.sampled_from(MUTATIONS))
    message = draw(REQUESTS[verb.request])
    mutation, payload = damage(draw, service, verb, mutation, message)
    return mutation, payload, message


def damage(
    draw: st.DrawFn, service: str, verb: VerbContract, mutation: str, message: m.Message
) -> tuple[str, bytes]:
    """(the mutation applied, payload): `message` encoded, then damaged by `mutation`."""
    frame = codec.encode_frame(message)
    header, data = split_frame(frame)
    if mutation == "valid":
        return mutation, codec.encode(message)[0]
    if mutation == "truncate":
        return mutation, frame[: draw(st.integers(0, max(0, len(frame) - 1)))]
    if mutation == "flip_bytes":
        damaged = bytearray(frame)
        for _ in range(draw(st.integers(1, 8))):
            damaged[draw(st.integers(0, len(damaged) - 1))] ^= draw(st.integers(1, 255))
        return mutation, bytes(damaged)
    if mutation == "wrong_type_tag":
        tag = draw(st.sampled_from(["", "Message", "ErrorReply", verb.request.__name__ + "X", 7]))
        return mutation, join_frame({**header, "type": tag}, data)
    if mutation == "other_message":
        other = draw(st.sampled_from([t for t in OTHER_MESSAGES if t is not verb.request]))
        return mutation, codec.encode_frame(draw(MESSAGES[other]))
    if mutation == "body_leaf":
        paths = list(leaves(header["body"]))
        if not paths:
            return mutation, join_frame(
                {**header, "body": draw(st.sampled_from([[], 1, "x"]))}, data
            )
        path = draw(st.sampled_from(paths))
        value = draw(st.sampled_from(ADVERSARIAL_VALUES))
        return mutation, join_frame({**header, "body": replaced(header["body"], path, value)}, data)
    if mutation == "array_entry" and header["arrays"]:
        index = draw(st.integers(0, len(header["arrays"]) - 1))
        entry = dict(header["arrays"][index])
        field = draw(st.sampled_from(["dtype", "shape", "shape_consistent", "offset", "nbytes"]))
        if field == "dtype":
            entry["dtype"] = draw(st.sampled_from(["<f8", "<f2", "|u1", "|b1", ">f4", "O", "V8"]))
        elif field == "shape":
            entry["shape"] = draw(
                st.sampled_from([[], [0], [-1, 3], [2**40, 3], [1] * 40, ["3"], [1.5]])
            )
        elif field == "shape_consistent":  # a different length, bytes to match: lengths differ
            itemsize = np.dtype(entry["dtype"]).itemsize
            rows = draw(st.integers(0, 5))
            tail = entry["shape"][1:]
            entry["shape"] = [rows, *tail]
            entry["nbytes"] = rows * int(np.prod(tail, dtype=np.int64)) * itemsize
        else:
            entry[field] = draw(st.sampled_from([-1, 2**62, len(data) + 8, None, "0"]))
        arrays = [*header["arrays"][:index], entry, *header["arrays"][index + 1 :]]
        return f"{mutation}:{field}", join_frame({**header, "arrays": arrays}, data)
    if mutation == "nan_data" and header["arrays"]:
        floats = [a for a in header["arrays"] if a["dtype"] in ("<f2", "<f4", "<f8")]
        if floats:
            entry = draw(st.sampled_from(floats))
            dtype = np.dtype(entry["dtype"])
            poison = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
            count = entry["nbytes"] // dtype.itemsize
            if count:
                damaged = bytearray(data)
                at = entry["offset"] + draw(st.integers(0, count - 1)) * dtype.itemsize
                damaged[at : at + dtype.itemsize] = np.array(poison, dtype).tobytes()
                return mutation, join_frame(header, bytes(damaged))
    if mutation == "huge_data" and header["arrays"]:
        # Finite but huge float array data (the dtype's largest values), in one element or
        # the whole array: allowed on the wire, so the code behind validation must cope.
        floats = [a for a in header["arrays"] if a["dtype"] in ("<f2", "<f4", "<f8")]
        if floats:
            entry = draw(st.sampled_from(floats))
            dtype = np.dtype(entry["dtype"])
            largest = float(np.finfo(dtype).max)
            value = draw(st.sampled_from([largest, -largest, largest / 3, 1e4]))
            count = entry["nbytes"] // dtype.itemsize
            if count:
                damaged = bytearray(data)
                if draw(st.booleans()):
                    start, stop = entry["offset"], entry["offset"] + entry["nbytes"]
                    damaged[start:stop] = np.full(count, value, dtype).tobytes()
                else:
                    at = entry["offset"] + draw(st.integers(0, count - 1)) * dtype.itemsize
                    damaged[at : at + dtype.itemsize] = np.array(value, dtype).tobytes()
                return mutation, join_frame(header, bytes(damaged))
    if mutation == "plain_json_leaf":
        body = header["body"]  # arrays, if any, stay {"$array": i}: invalid as plain JSON
        paths = list(leaves(body))
        if paths:
            body = replaced(
                body, draw(st.sampled_from(paths)), draw(st.sampled_from(ADVERSARIAL_VALUES))
            )
        return mutation, json.dumps(body).encode()
    if mutation == "scalar_leaf":
        # A scalar of the body (a float, an int, or a null: an optional field left out)
        # replaced by a hostile scalar, a float leaf one time in two when there is one; in
        # a frame, or as plain JSON when the message has no arrays. The mutation name
        # carries the leaf's type and the value's kind (`scalar_kind`): NaN/inf or huge
        # where a float was must be a bad_request.
        body_leaves = [path for path in leaves(header["body"]) if "$array" not in path]
        kinds = {path: _leaf_type(value_at(header["body"], path)) for path in body_leaves}
        scalars = [path for path, kind in kinds.items() if kind is not None]
        floats = [path for path in scalars if kinds[path] == "float"]
        if scalars:
            path = draw(st.sampled_from(floats if floats and draw(st.booleans()) else scalars))
            leaf_type = kinds[path]
            value = draw(hostile_scalars)
            body = replaced(header["body"], path, value)
            name = f"{mutation}:{leaf_type}:{scalar_kind(value)}"
            if not header["arrays"] and draw(st.booleans()):
                return name, json.dumps(body).encode()
            return name, join_frame({**header, "body": body}, data)
    if mutation == "float_field":
        # A float field of the request type (`float_paths`, from the message classes; an
        # optional one left out or null is put in) set to NaN/inf or a huge value, where
        # the body has room for it (its list non-empty, its part present): a bad_request.
        paths = [path for path in float_paths(verb.request) if fits(header["body"], path)]
        if paths:
            path = draw(st.sampled_from(paths))
            value = draw(non_finite_floats | huge_floats)
            body = put(header["body"], path, value)
            name = f"{mutation}:{scalar_kind(value)}"
            if not header["arrays"] and draw(st.booleans()):
                return name, json.dumps(body).encode()
            return name, join_frame({**header, "body": body}, data)
    if mutation == "oversize" and verb.max_payload_bytes <= 1024 * 1024:
        limit = CONFIG.small_limit_bytes if SMALL_LIMIT_VERBS.get(service) == verb.name else None
        size = (limit or verb.max_payload_bytes) + draw(st.integers(1, 4096))
        return mutation, frame + bytes(max(0, size - len(frame)))
    return "random_bytes", draw(st.binary(min_size=0, max_size=512))


OUTCOMES: dict[str, Counter[str]] = defaultdict(Counter)
FAILURES: list[str] = []


@pytest.fixture(scope="module")
def fuzz_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    limits = ",".join(f"{verb}={CONFIG.small_limit_bytes}" for verb in SMALL_LIMIT_VERBS.values())
    local = make_stack(tmp_path_factory.mktemp("fuzz"), env={"LENSDFF_MAX_PAYLOAD": limits})
    local.up(timeout_s=180)
    try:
        yield local
    finally:
        local.down()
        report = os.environ.get("LENSDFF_FUZZ_REPORT")
        if report:
            Path(report).write_text(
                json.dumps(
                    {
                        "cases": sum(sum(c.values()) for c in OUTCOMES.values()),
                        "seeds": list(SEEDS),
                        "verbs": len(OUTCOMES),
                        "outcomes": {k: dict(v) for k, v in sorted(OUTCOMES.items())},
                        "failures": FAILURES,
                    },
                    indent=1,
                )
            )


@pytest.fixture(scope="module")
def fuzz_client(fuzz_stack: LocalStack) -> Iterator[Client]:
    with fuzz_stack.connect() as connected:
        yield connected


@pytest.fixture(scope="module")
def live(fuzz_client: Client) -> Live:
    return gather_live(fuzz_client)


def gather_live(fuzz_client: Client, add_demos: bool = True) -> Live:
    """What the live stack accepts: perception's backend, two scenes of the evaluator (its
    `make_scene`), the demo object perceived in two demo views, prompt features, and one
    stored demo per DEMO_PRIMITIVES (`add_demos` false: the demos the store already holds
    of the backend, nothing written)."""
    # Here, not at the top: the hand package imports torch, which collection need not wait for.
    from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_UPPER_RAD

    health = fuzz_client.request("perception", "health", timeout_s=30)
    assert isinstance(health, m.Health)
    backend, dim = health.backends["vision_language"], int(health.backends["feature_dim"])
    scenes = []
    for seed, objects in ((3, [DEMO_OBJECT]), (2000, [DEMO_OBJECT, "sugar box", "plum"])):
        made = fuzz_client.request(
            "evaluator",
            "scene",
            m.SceneRequest(seed=seed, objects=objects, n_objects=len(objects)),
            timeout_s=60,
        )
        assert isinstance(made, m.SceneReply)
        scenes.append(made.scene)
    observed = fuzz_client.request(
        "evaluator",
        "observe",
        m.ObserveRequest(scene=scenes[0], view_set="demo", target=DEMO_OBJECT),
        timeout_s=60,
    )
    assert isinstance(observed, m.ObserveReply)
    clouds: list[m.ObjectCloud] = []
    for view in observed.observations:
        try:
            perceived = fuzz_client.request(
                "perception",
                "perceive",
                m.PerceiveRequest(observation=view, prompt=LIVE_PROMPTS[0], voxel_m=0.003),
                timeout_s=60,
            )
        except NotFoundError:
            continue
        assert isinstance(perceived, m.PerceiveReply) and perceived.backend == backend
        clouds.append(perceived.cloud)
        if len(clouds) == 2:
            break
    assert clouds, "perception found the demo object in none of its demo views"
    text = fuzz_client.request(
        "perception", "embed_text", m.TextRequest(prompts=list(LIVE_PROMPTS)), timeout_s=30
    )
    assert isinstance(text, m.TextFeatures) and text.features.shape == (len(LIVE_PROMPTS), dim)
    demos = []
    if not add_demos:
        listed = fuzz_client.request("distill", "demos/list", timeout_s=30)
        assert isinstance(listed, m.DemoList)
        demos = [demo for demo in listed.demos if demo.backend == backend]
    for primitive in DEMO_PRIMITIVES if add_demos else ():
        added = fuzz_client.request(
            "distill",
            "demos/add",
            m.DemoAddRequest(
                object_name=DEMO_OBJECT,
                prompt=LIVE_PROMPTS[0],
                primitive=primitive,
                backend=backend,
                language_feature=text.features[0],
                views=clouds,
                grasp=can_wrap(scenes[0]).model_copy(update={"primitive": primitive}),
            ),
            timeout_s=60,
        )
        assert isinstance(added, m.DemoAddReply)
        demos.append(added.demo)
    return Live(
        backend,
        dim,
        tuple(scenes),
        tuple(clouds),
        text.features,
        tuple(demos),
        JOINT_LOWER_RAD,
        JOINT_UPPER_RAD,
    )


def send(
    client: Client, service: str, verb: str, payload: bytes, timeout_s: float = CONFIG.timeout_s
) -> tuple[str, float, m.Message | None]:
    """('ok' or the error code, seconds, the reply if ok); a reply that fails to decode is
    'internal'."""
    started = time.monotonic()
    reply = None
    try:
        reply = client.request_bytes(service, verb, payload, timeout_s=timeout_s)
        outcome = "ok"
    except LensdffError as error:
        outcome = error.code
        if outcome not in CONFIG.accepted_errors:
            FAILURES.append(f"{service}/{verb}: {error}"[:300])
    return outcome, time.monotonic() - started, reply


def must_refuse(mutation: str) -> bool:
    """Whether a case's payload can only be a `bad_request`: over the size limit, or NaN,
    inf or a huge number in a float field."""
    mutation = mutation.removeprefix("near:")
    return mutation in (
        "oversize",
        "scalar_leaf:float:non_finite",
        "scalar_leaf:float:huge",
        "float_field:non_finite",
        "float_field:huge",
    )


@pytest.mark.parametrize(("service", "verb"), VERBS, ids=[f"{s}/{v.name}" for s, v in VERBS])
def test_every_verb_answers_hostile_payloads_typed(
    fuzz_stack: LocalStack, fuzz_client: Client, live: Live, service: str, verb: VerbContract
) -> None:
    pid = fuzz_stack.processes[service].pid
    name = f"{service}/{verb.name}"
    near = NEAR_VALID[name](live) if name in NEAR_VALID else None

    def fuzz(case: tuple[str, bytes, m.Message]) -> None:
        mutation, payload, request = case
        outcome, elapsed, reply = send(fuzz_client, service, verb.name, payload)
        OUTCOMES[name][f"{mutation}->{outcome}"] += 1
        assert outcome == "ok" or outcome in CONFIG.accepted_errors, (mutation, outcome)
        assert elapsed < CONFIG.timeout_s, (mutation, elapsed)
        if must_refuse(mutation):
            assert outcome == "bad_request", (mutation, outcome)
        if reply is not None and mutation.removeprefix("near:") == "valid":
            check_reply(request, reply)

    for index, seed in enumerate(SEEDS):
        replay = f"{name}, seed={seed} (replay: LENSDFF_FUZZ_SEED={seed})"
        run = settings(
            max_examples=cases_of_seed(index),
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )(hypothesis_seed(seed)(given(case=payloads(service, verb, near))(fuzz)))
        try:
            run()
        except Exception as error:
            raise AssertionError(f"{replay}: {type(error).__name__}: {error}") from error
        alive = fuzz_stack.processes[service].alive()
        assert alive and fuzz_stack.processes[service].pid == pid, f"{replay}: service died"
    if near is not None:  # the near-valid requests reach the code behind validation
        near_ok = sum(
            n for k, n in OUTCOMES[name].items() if k.startswith("near:") and k.endswith("->ok")
        )
        assert near_ok > 0, f"seeds {SEEDS}: {dict(OUTCOMES[name])}"
    health = fuzz_client.request(service, "health", timeout_s=5)
    assert isinstance(health, m.Health) and health.pid == pid


@pytest.mark.parametrize(("service", "verb"), sorted(SMALL_LIMIT_VERBS.items()))
def test_oversize_is_refused_before_decoding(fuzz_client: Client, service: str, verb: str) -> None:
    """Garbage past the limit is refused for its size: it is never decoded."""
    for size in (CONFIG.small_limit_bytes + 1, 4 * CONFIG.small_limit_bytes):
        started = time.monotonic()
        with pytest.raises(LensdffError) as raised:
            fuzz_client.request_bytes(service, verb, b"\xff" * size, timeout_s=5)
        assert raised.value.code == "bad_request" and raised.value.service == service
        assert f"exceeds the {CONFIG.small_limit_bytes}-byte limit of {service}/{verb}" in (
            raised.value.message
        )
        assert time.monotonic() - started < 2
    # Just under the limit, the same garbage is decoded (and refused as not a message).
    with pytest.raises(LensdffError, match="neither a LensDFF frame") as raised:
        fuzz_client.request_bytes(service, verb, b"\xff" * CONFIG.small_limit_bytes, timeout_s=5)
    assert raised.value.code == "bad_request"
