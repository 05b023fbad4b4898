"""Hypothesis strategies for every message, reused by codec round trips and fuzzing."""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from lensdff.shared import messages as m

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32)
names = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=24)
prompts = st.text(min_size=1, max_size=60)


def float_array(dtype: str, shape: Any) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.dtype(dtype), shape, elements=finite)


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
        stamp_s=draw(st.none() | st.floats(0, 1e9)),
    )


@st.composite
def clouds(draw: st.DrawFn, max_points: int = 16, max_dim: int = 8) -> m.ObjectCloud:
    n = draw(st.integers(0, max_points))
    d = draw(st.integers(1, max_dim))
    return m.ObjectCloud(
        points_world=draw(float_array("float32", (n, 3))),
        normals_world=draw(float_array("float32", (n, 3))),
        colors_rgb=draw(hnp.arrays(np.uint8, (n, 3))),
        features=draw(float_array("float32", (n, d))),
    )


primitives = st.sampled_from(m.PRIMITIVES)
joints = float_array("float64", (m.NUM_HAND_JOINTS,))


@st.composite
def grasps(draw: st.DrawFn) -> m.Grasp:
    return m.Grasp(
        primitive=draw(primitives),
        T_world_palm=draw(poses()),
        joints_pre_rad=draw(joints),
        joints_target_rad=draw(joints),
        energy=draw(st.none() | st.floats(-1e6, 1e6)),
        demo_id=draw(st.none() | names),
    )


@st.composite
def scene_objects(draw: st.DrawFn) -> m.SceneObject:
    return m.SceneObject(
        name=draw(names),
        category=draw(names),
        seed=draw(st.integers(0, 2**31)),
        T_world_object=draw(poses()),
        mass_kg=draw(st.floats(0.01, 5)),
        friction=draw(st.floats(0.1, 2)),
    )


scenes = st.builds(
    m.Scene,
    scene_id=names,
    seed=st.integers(0, 2**31),
    table_height_m=st.floats(0, 1),
    objects=st.lists(scene_objects(), max_size=3),
)
grasp_results = st.builds(
    m.GraspResult,
    held_s=st.floats(0, 3),
    held_over_s=st.dictionaries(st.sampled_from(["0", "1", "2", "3"]), st.booleans()),
    contacts_at_gravity=st.integers(0, 20),
    pregrasp_penetration=st.booleans(),
)
demos = st.builds(
    m.Demo,
    object_name=names,
    prompt=prompts,
    primitive=primitives,
    views=st.lists(observations(max_side=4), min_size=1, max_size=2),
    grasp=grasps(),
)
demo_summaries = st.builds(
    m.DemoSummary,
    demo_id=names,
    object_name=names,
    prompt=prompts,
    primitive=primitives,
    backend=names,
    feature_dim=st.integers(1, 1024),
    created_s=st.floats(0, 2e9),
)


@st.composite
def text_features(draw: st.DrawFn) -> m.TextFeatures:
    n = draw(st.integers(0, 4))
    return m.TextFeatures(backend=draw(names), features=draw(float_array("float32", (n, 8))))


@st.composite
def perceive_replies(draw: st.DrawFn) -> m.PerceiveReply:
    cloud = draw(clouds())
    d = cloud.features.shape[1]
    return m.PerceiveReply(
        backend=draw(names),
        cloud=cloud,
        language_feature=draw(float_array("float32", (d,))),
        confidence=draw(st.floats(0, 1)),
        bbox_xyxy=draw(st.tuples(*[st.integers(0, 640)] * 4)),
    )


MESSAGES: dict[type[m.Message], st.SearchStrategy[Any]] = {
    m.HealthRequest: st.just(m.HealthRequest()),
    m.Health: st.builds(
        m.Health,
        service=names,
        instance_id=names,
        version=names,
        status=st.sampled_from(["ok", "degraded"]),
        uptime_s=st.floats(0, 1e6),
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
    m.PerceiveRequest: st.builds(m.PerceiveRequest, observation=observations(), prompt=prompts),
    m.PerceiveReply: perceive_replies(),
    m.DemoAddRequest: st.builds(m.DemoAddRequest, demo=demos),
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
    ),
    m.GraspReply: st.builds(
        m.GraspReply,
        grasps=st.lists(grasps(), max_size=3),
        timings_s=st.dictionaries(names, st.floats(0, 100), max_size=3),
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
}
