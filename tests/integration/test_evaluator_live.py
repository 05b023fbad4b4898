"""The evaluator over the live stack: scene -> observe -> evaluate, and render, through Zenoh."""

from __future__ import annotations

import numpy as np
import pytest
from grasps import can_wrap
from lensdff.evaluator.config import EvaluatorSettings
from lensdff.evaluator.service import EvaluatorService
from lensdff.shared import codec
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import BadRequestError

pytestmark = pytest.mark.slow


def _wrap(scene: m.Scene, offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> m.Grasp:
    return can_wrap(scene, offset_world=np.asarray(offset))


def test_scene_observe_evaluate_over_zenoh(client: Client) -> None:
    reply = client.request(
        "evaluator",
        "scene",
        m.SceneRequest(seed=3, objects=["soup can"], n_objects=1),
        timeout_s=60,
    )
    assert isinstance(reply, m.SceneReply)
    scene = reply.scene
    assert [item.name for item in scene.objects] == ["soup can"]

    views = client.request(
        "evaluator",
        "observe",
        m.ObserveRequest(scene=scene, view_set="demo", target="soup can"),
        timeout_s=60,
    )
    assert isinstance(views, m.ObserveReply) and len(views.observations) == 4
    for observation in views.observations:
        assert observation.rgb.shape == (480, 640, 3) and observation.depth_m.shape == (480, 640)
        assert (observation.depth_m > 0).mean() > 0.05  # the table and the can are in view

    grasps = [_wrap(scene), _wrap(scene, (-0.10, 0.0, 0.0))]
    result = client.request(
        "evaluator",
        "evaluate",
        m.EvaluateRequest(scene=scene, target="soup can", grasps=grasps),
        timeout_s=120,
    )
    assert isinstance(result, m.EvaluateReply)
    held, missed = result.results
    assert held.held_over_s["3"] and not missed.held_over_s["0"]


def test_bad_grasps_and_scenes_are_typed_errors(client: Client) -> None:
    scene = client.request(
        "evaluator", "scene", m.SceneRequest(seed=3, objects=["soup can"], n_objects=1)
    ).scene
    bent = _wrap(scene)
    joints = bent.joints_target_rad.copy()
    joints[1] = 3.0
    with pytest.raises(BadRequestError, match="thumb_j1"):
        client.request(
            "evaluator",
            "evaluate",
            m.EvaluateRequest(
                scene=scene,
                target="soup can",
                grasps=[bent.model_copy(update={"joints_target_rad": joints})],
            ),
        )
    with pytest.raises(BadRequestError, match="not in scene"):
        client.request(
            "evaluator",
            "evaluate",
            m.EvaluateRequest(scene=scene, target="mug", grasps=[_wrap(scene)]),
        )
    with pytest.raises(BadRequestError):
        client.request("evaluator", "scene", m.SceneRequest(seed=1, objects=["flying saucer"]))
    assert client.request("evaluator", "health").status == "ok"


def test_render_over_zenoh_gives_a_picture_of_the_grasp(client: Client) -> None:
    scene = client.request(
        "evaluator", "scene", m.SceneRequest(seed=3, objects=["soup can"], n_objects=1)
    ).scene
    reply = client.request(
        "evaluator",
        "render",
        m.RenderRequest(scene=scene, target="soup can", grasp=_wrap(scene), width=320, height=240),
        timeout_s=60,
    )
    assert isinstance(reply, m.RenderReply) and reply.rgb.shape == (240, 320, 3)
    assert reply.rgb.dtype == np.uint8
    # Not blank: the table, the can and the hand make many distinct colours.
    assert reply.rgb.reshape(-1, 3).std(axis=0).max() > 10
    assert len(np.unique(reply.rgb.reshape(-1, 3), axis=0)) > 50
    assert reply.contacts is not None and reply.contacts >= 1  # the fingers closed on it
    with pytest.raises(BadRequestError, match="no object 'mug'"):
        client.request(
            "evaluator",
            "render",
            m.RenderRequest(scene=scene, target="mug", grasp=_wrap(scene)),
            timeout_s=60,
        )
    assert client.request("evaluator", "health").status == "ok"


def test_results_do_not_depend_on_the_worker_count() -> None:
    from lensdff.shared.sim.scene import make_scene

    scene = make_scene(3, ["soup can"], n_objects=1)
    offsets = [(0.0, 0.0, 0.0), (0.0, 0.01, 0.0), (-0.1, 0.0, 0.0), (0.0, 0.0, 0.02)]
    request = m.EvaluateRequest(
        scene=scene, target="soup can", grasps=[_wrap(scene, o) for o in offsets]
    )
    results = []
    for workers in (1, 2):
        service = EvaluatorService(RuntimeSettings(), EvaluatorSettings(workers=workers))
        try:
            results.append(service.evaluate(request).results)
        finally:
            service.close()
    replies = [codec.encode_frame(m.EvaluateReply(results=r)) for r in results]
    assert replies[0] == replies[1]  # to the last bit
