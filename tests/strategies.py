"""Hypothesis strategies for every message, reused by codec round trips and fuzzing.

`MESSAGES` draws valid messages (floats anywhere in their fields' ranges, the range ends
included); `hostile_scalars` draws what a scalar field of a message must survive:
non-finite, huge and wrong-typed values (`scalar_kind` tells which kind a value is).
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Iterator
from typing import Annotated, Any, Literal, Union

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from lensdff.shared import messages as m
from lensdff.shared.arrays import ArraySpec
from pydantic import BaseModel

names = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=24)
prompts = st.text(min_size=1, max_size=60)

# ---- scalars a message must refuse (or coerce) --------------------------------------
NON_FINITE = (math.nan, math.inf, -math.inf)
# Beyond every float field's range (the largest bound, messages.MAX_ABS_ENERGY, is 1e12).
HUGE_FLOAT_MIN = 1e13
non_finite_floats = st.sampled_from(NON_FINITE)
huge_floats = st.sampled_from([1e308, -1e308, 1.7976931348623157e308, 3.4e38, -1e40]) | st.floats(
    HUGE_FLOAT_MIN, 1e308
).flatmap(lambda x: st.sampled_from([x, -x]))
# Huge, and just past int32/int64 (an int field's bounds, or numpy's).
huge_ints = st.sampled_from([2**31, -(2**31) - 1, 2**63, -(2**63) - 1, 2**64, 10**40, -(10**40)])
# Not a number: refused by a float field, except what pydantic's lax mode coerces (a
# numeric string such as "0.5", a bool); none of them may crash a service.
wrong_typed_scalars = st.sampled_from(
    ["", "nan", "inf", "-Infinity", "0.5", "1e400", "x", True, False, None, [], {}, [0.5]]
) | st.text(max_size=12)
hostile_scalars = st.one_of(non_finite_floats, huge_floats, huge_ints, wrong_typed_scalars)


def scalar_kind(value: Any) -> str:
    """'non_finite'; 'huge' (|x| >= HUGE_FLOAT_MIN, ints too: out of every float field's
    range); 'number' (an int below that); or 'wrong_type' (not a number, or a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "wrong_type"
    if isinstance(value, float) and not math.isfinite(value):
        return "non_finite"
    return "huge" if abs(value) >= HUGE_FLOAT_MIN else "number"


# ---- where the float fields of a message are ------------------------------------------
Path = tuple[str | int, ...]
MAP_KEY = "k"  # the key a float map's value is put under


def float_paths(model: type[BaseModel], prefix: Path = ()) -> Iterator[Path]:
    """The path (field names, list index 0, map key `MAP_KEY`) of every float scalar under
    `model`."""
    for name, info in model.model_fields.items():
        yield from _walk(info.annotation, (*prefix, name))


def _walk(tp: Any, path: Path) -> Iterator[Path]:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is float:
        yield path
    elif origin is Annotated:
        if not any(isinstance(meta, ArraySpec) for meta in tp.__metadata__):
            yield from _walk(args[0], path)
    elif origin in (Union, types.UnionType):
        for arg in args:
            yield from _walk(arg, path)
    elif origin is list:
        yield from _walk(args[0], (*path, 0))
    elif origin is tuple:
        for index, arg in enumerate(a for a in args if a is not Ellipsis):
            yield from _walk(arg, (*path, index))
    elif origin is dict:
        yield from _walk(args[1], (*path, MAP_KEY))
    elif isinstance(tp, type) and issubclass(tp, BaseModel):
        yield from float_paths(tp, path)
    else:  # str, int, bool, Literal, np.ndarray (arrays are not scalars), Any
        assert tp in (str, int, bool, type(None), np.ndarray, Any) or origin is Literal, (
            f"{'.'.join(map(str, path))}: the walker does not know {tp!r}"
        )


table_z = st.floats(-m.MAX_ABS_TABLE_Z_M, m.MAX_ABS_TABLE_Z_M)
energies = st.floats(-1e6, 1e6) | st.sampled_from([-m.MAX_ABS_ENERGY, m.MAX_ABS_ENERGY])
timestamps = st.floats(0, 2e9) | st.sampled_from([0.0, m.MAX_TIMESTAMP_S])
durations = st.floats(0, 100) | st.sampled_from([0.0, m.MAX_DURATION_S])
cosines = st.floats(-1, 1)


def float_array(dtype: str, shape: Any) -> st.SearchStrategy[np.ndarray]:
    """Finite values the dtype holds exactly (a float32 value drawn for a float16 array
    is rounded, and a subnormal one may flush to zero: hypothesis refuses both)."""
    width = np.dtype(dtype).itemsize * 8
    elements = st.floats(
        -1e3, 1e3, allow_nan=False, allow_infinity=False, allow_subnormal=False, width=width
    )
    return hnp.arrays(np.dtype(dtype), shape, elements=elements)


@st.composite
def rotations(draw: st.DrawFn) -> np.ndarray:
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)), dtype=np.float64)
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = draw(rotations())
    T[:3, 3] = draw(st.lists(st.floats(-2, 2), min_size=3, max_size=3))
    return T


@st.composite
def observations(draw: st.DrawFn, max_side: int = 8) -> m.Observation:
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(1, max_side))
    depth = draw(hnp.arrays(np.float32, (h, w), elements=st.floats(0, 5, width=32)))
    K = np.array(
        [[draw(st.floats(1, 1e3)), 0, w / 2], [0, draw(st.floats(1, 1e3)), h / 2], [0, 0, 1]]
    )
    return m.Observation(
        rgb=draw(hnp.arrays(np.uint8, (h, w, 3))),
        depth_m=depth,
        K=K,
        T_world_camera=draw(poses()),
        stamp_s=draw(st.none() | timestamps),
    )


@st.composite
def clouds(draw: st.DrawFn, max_points: int = 16, dim: int | None = None) -> m.ObjectCloud:
    n = draw(st.integers(1, max_points))
    d = dim if dim is not None else draw(st.integers(1, 8))
    return m.ObjectCloud(
        points_world=draw(float_array("float32", (n, 3))),
        normals_world=draw(float_array("float32", (n, 3))),
        colors_rgb=draw(hnp.arrays(np.uint8, (n, 3))),
        features=draw(float_array("float16", (n, d))),
    )


@st.composite
def fields(draw: st.DrawFn, dim: int = 4, max_points: int = 12) -> m.FeatureField:
    n = draw(st.integers(1, max_points))
    common = dict(
        points_world=draw(float_array("float32", (n, 3))),
        normals_world=draw(float_array("float32", (n, 3))),
    )
    if draw(st.booleans()):
        return m.FeatureField(
            **common,
            scalars=draw(float_array("float32", (n,))),
            direction=draw(float_array("float32", (dim,))),
        )
    return m.FeatureField(**common, features=draw(float_array("float16", (n, dim))))


primitives = st.sampled_from(m.PRIMITIVES)
joints = float_array("float64", (m.NUM_HAND_JOINTS,))


@st.composite
def grasps(draw: st.DrawFn) -> m.Grasp:
    return m.Grasp(
        primitive=draw(primitives),
        T_world_palm=draw(poses()),
        joints_pre_rad=draw(joints),
        joints_target_rad=draw(joints),
        energy=draw(st.none() | energies),
        energy_terms=draw(st.dictionaries(names, energies, max_size=3)),
        demo_id=draw(st.none() | names),
    )


@st.composite
def scene_objects(draw: st.DrawFn) -> m.SceneObject:
    return m.SceneObject(
        name=draw(names),
        category=draw(names),
        seed=draw(st.integers(0, 2**31)),
        T_world_object=draw(poses()),
        mass_kg=draw(st.floats(0.01, 5) | st.just(100.0)),
        friction=draw(st.floats(0.1, 2) | st.just(10.0)),
    )


scenes = st.builds(
    m.Scene,
    scene_id=names,
    seed=st.integers(0, 2**31),
    table_height_m=st.floats(0, 2),
    objects=st.lists(scene_objects(), max_size=3),
)
grasp_results = st.builds(
    m.GraspResult,
    held_s=st.floats(0, 3) | st.just(m.MAX_DURATION_S),
    held_over_s=st.dictionaries(st.sampled_from(["0", "1", "2", "3"]), st.booleans()),
    contacts_at_gravity=st.integers(0, 20),
    pregrasp_penetration=st.booleans(),
    target_penetration=st.booleans(),
    joints_at_contact_rad=st.none() | joints,
)
demo_summaries = st.builds(
    m.DemoSummary,
    demo_id=names,
    object_name=names,
    prompt=prompts,
    primitive=primitives,
    backend=names,
    feature_dim=st.integers(1, 1024),
    num_points=st.integers(1, 10**6),
    created_s=timestamps,
    validation_held=st.none() | st.integers(0, 10),
    validation_grasps=st.none() | st.integers(10, 100),
)


@st.composite
def text_features(draw: st.DrawFn) -> m.TextFeatures:
    n = draw(st.integers(0, 4))
    return m.TextFeatures(backend=draw(names), features=draw(float_array("float32", (n, 8))))


@st.composite
def perceive_replies(draw: st.DrawFn) -> m.PerceiveReply:
    cloud = draw(clouds())
    d = cloud.features.shape[1]
    h, w = draw(st.integers(1, 8)), draw(st.integers(1, 8))
    return m.PerceiveReply(
        backend=draw(names),
        cloud=cloud,
        mask=draw(hnp.arrays(np.bool_, (h, w))),
        bbox_xyxy=draw(st.tuples(*[st.integers(0, 640)] * 4)),
        language_feature=draw(float_array("float32", (d,))),
        score=draw(cosines),
        candidate_scores=draw(st.lists(cosines, max_size=4)),
        timings_s=draw(st.dictionaries(names, durations, max_size=3)),
    )


@st.composite
def demo_add_requests(draw: st.DrawFn) -> m.DemoAddRequest:
    d = draw(st.integers(1, 8))
    return m.DemoAddRequest(
        object_name=draw(names),
        prompt=draw(prompts),
        primitive=draw(primitives),
        backend=draw(names),
        language_feature=draw(float_array("float32", (d,))),
        views=draw(st.lists(clouds(dim=d), min_size=1, max_size=3)),
        grasp=draw(grasps()),
        voxel_m=draw(st.none() | st.floats(0.001, 0.1)),
    )


@st.composite
def demo_get_replies(draw: st.DrawFn) -> m.DemoGetReply:
    cloud = draw(clouds())
    return m.DemoGetReply(
        demo=draw(demo_summaries),
        cloud=cloud,
        language_feature=draw(float_array("float32", (cloud.features.shape[1],))),
        grasp=draw(grasps()),
    )


@st.composite
def field_requests(draw: st.DrawFn) -> m.FieldRequest:
    d = draw(st.integers(1, 8))
    return m.FieldRequest(
        primitive=draw(primitives),
        backend=draw(names),
        test_views=draw(st.lists(clouds(dim=d), min_size=1, max_size=2)),
        test_language_feature=draw(float_array("float32", (d,))),
        mode=draw(st.sampled_from(m.MODES)),
        demo_id=draw(st.none() | names),
        retrieval=draw(st.none() | st.sampled_from(m.RETRIEVAL_RULES)),
    )


@st.composite
def field_replies(draw: st.DrawFn) -> m.FieldReply:
    return m.FieldReply(
        demo=draw(demo_summaries),
        demo_grasp=draw(grasps()),
        demo_field=draw(fields()),
        test_field=draw(fields()),
        similarity=draw(cosines),
        tau=draw(st.floats(-1, 1)),
        branch=draw(st.sampled_from(["own", "fused", "demo", "raw"])),
        retrieval_scores=draw(st.dictionaries(names, cosines, max_size=3)),
        retrieval_validated=draw(st.dictionaries(names, st.floats(0, 1), max_size=3)),
    )


@st.composite
def sample_requests(draw: st.DrawFn) -> m.SampleRequest:
    # Either side of the sampler's 20-point minimum: refused, or sampled.
    n = draw(st.integers(1, 40))
    return m.SampleRequest(
        primitive=draw(primitives),
        points_world=draw(float_array("float32", (n, 3))),
        normals_world=draw(st.none() | float_array("float32", (n, 3))),
        num_grasps=draw(st.integers(1, 100)),
        seed=draw(st.integers(0, 1000)),
        table_z_m=draw(st.none() | table_z),
    )


MESSAGES: dict[type[m.Message], st.SearchStrategy[Any]] = {
    m.HealthRequest: st.just(m.HealthRequest()),
    m.Health: st.builds(
        m.Health,
        service=names,
        instance_id=names,
        version=names,
        status=st.sampled_from(["ok", "degraded"]),
        uptime_s=st.floats(0, 1e6) | st.just(m.MAX_TIMESTAMP_S),
        pid=st.integers(1, 2**22),
        prefix=names,
        verbs=st.lists(names, max_size=4),
        backends=st.dictionaries(names, names, max_size=3),
        workers=st.integers(1, 64),
        queue_depth=st.integers(0, 64),
        queue_capacity=st.integers(1, 128),
    ),
    m.PingRequest: st.builds(
        m.PingRequest,
        payload=hnp.arrays(np.uint8, st.integers(0, 4096)),
        delay_s=st.floats(0, m.MAX_PING_DELAY_S),
    ),
    m.PingReply: st.builds(
        m.PingReply, service=names, payload=hnp.arrays(np.uint8, st.integers(0, 4096))
    ),
    m.ErrorReply: st.builds(
        m.ErrorReply,
        code=st.sampled_from(m.ErrorCode.__args__),  # type: ignore[attr-defined]
        message=st.text(max_size=200),
        service=st.none() | names,
        verb=st.none() | names,
        details=st.dictionaries(names, st.text(max_size=20) | st.integers(), max_size=3),
    ),
    m.TextRequest: st.builds(m.TextRequest, prompts=st.lists(prompts, min_size=1, max_size=5)),
    m.TextFeatures: text_features(),
    m.PerceiveRequest: st.builds(
        m.PerceiveRequest,
        observation=observations(),
        prompt=prompts,
        voxel_m=st.none() | st.floats(0.001, 0.1),
    ),
    m.PerceiveReply: perceive_replies(),
    m.DemoAddRequest: demo_add_requests(),
    m.DemoGetRequest: st.builds(m.DemoGetRequest, demo_id=names),
    m.DemoGetReply: demo_get_replies(),
    m.DemoDeleteRequest: st.builds(m.DemoDeleteRequest, demo_id=names),
    m.DemoDeleteReply: st.builds(m.DemoDeleteReply, demo_id=names),
    m.DemoValidationRequest: st.builds(
        m.DemoValidationRequest,
        demo_id=names,
        held=st.integers(0, 50),
        grasps=st.integers(50, 100),
    ),
    m.DemoValidationReply: st.builds(m.DemoValidationReply, demo=demo_summaries),
    m.TauRequest: st.builds(
        m.TauRequest, backend=names, tau=st.none() | st.floats(-1.0, 1.0, allow_nan=False)
    ),
    m.TauReply: st.builds(
        m.TauReply, backend=names, tau=st.floats(-1.0, 1.0, allow_nan=False), tuned=st.booleans()
    ),
    m.FieldRequest: field_requests(),
    m.FieldReply: field_replies(),
    m.OptimizeRequest: st.builds(
        m.OptimizeRequest,
        primitive=primitives,
        demo_field=fields(),
        demo_grasp=grasps(),
        test_field=fields(),
        num_grasps=st.integers(1, 100),
        seed=st.integers(0, 1000),
        table_z_m=st.none() | table_z,
    ),
    m.SampleRequest: sample_requests(),
    m.DemoAddReply: st.builds(m.DemoAddReply, demo=demo_summaries),
    m.DemoListRequest: st.builds(
        m.DemoListRequest, primitive=st.none() | primitives, object_name=st.none() | names
    ),
    m.DemoList: st.builds(m.DemoList, demos=st.lists(demo_summaries, max_size=3)),
    m.GraspRequest: st.builds(
        m.GraspRequest,
        prompt=prompts,
        primitive=primitives,
        observations=st.lists(observations(max_side=4), min_size=1, max_size=2),
        num_grasps=st.integers(1, 100),
        mode=st.sampled_from(m.MODES),
        seed=st.integers(0, 1000),
        table_z_m=st.none() | table_z,
        sampler_only=st.booleans(),
        demo_id=st.none() | names,
        retrieval=st.none() | st.sampled_from(m.RETRIEVAL_RULES),
    ),
    m.GraspReply: st.builds(
        m.GraspReply,
        grasps=st.lists(grasps(), max_size=3),
        view_index=st.none() | st.integers(0, 31),
        demo_id=st.none() | names,
        similarity=st.none() | cosines,
        timings_s=st.dictionaries(names, durations, max_size=3),
        skipped_views=st.lists(st.text(max_size=40), max_size=3),
    ),
    m.SceneRequest: st.builds(
        m.SceneRequest,
        seed=st.integers(0, 2**31 - 1),
        objects=st.none() | st.lists(names, min_size=1, max_size=3),
        n_objects=st.integers(1, 3),
    ),
    m.SceneReply: st.builds(m.SceneReply, scene=scenes),
    m.ObserveRequest: st.builds(
        m.ObserveRequest,
        scene=scenes,
        view_set=st.sampled_from(["demo", "test"]),
        target=st.none() | names,
        width=st.integers(16, 1920),
        height=st.integers(16, 1080),
        depth_noise=st.booleans(),
        noise_seed=st.integers(0, 2**31),
    ),
    m.ObserveReply: st.builds(
        m.ObserveReply, observations=st.lists(observations(max_side=4), max_size=3)
    ),
    m.EvaluateRequest: st.builds(
        m.EvaluateRequest,
        scene=scenes,
        target=names,
        grasps=st.lists(grasps(), min_size=1, max_size=3),
    ),
    m.EvaluateReply: st.builds(m.EvaluateReply, results=st.lists(grasp_results, max_size=3)),
    m.RenderRequest: st.builds(
        m.RenderRequest,
        scene=scenes,
        target=names,
        grasp=grasps(),
        width=st.integers(m.MIN_RENDER_SIDE, m.MAX_RENDER_SIDE),
        height=st.integers(m.MIN_RENDER_SIDE, m.MAX_RENDER_SIDE),
        settle=st.booleans(),
        with_hand=st.booleans(),
    ),
    m.RenderReply: st.builds(
        m.RenderReply,
        rgb=st.integers(1, 4).flatmap(lambda h: hnp.arrays(np.uint8, (h, h + 1, 3))),
        contacts=st.none() | st.integers(0, 20),
    ),
}
