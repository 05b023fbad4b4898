"""The whole pipeline over the live stack: perception, demo recording, retrieval, grasping.

Every call crosses Zenoh between separate processes, as it would across hosts.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from lensdff.app.record import record_demo, scene_of
from lensdff.app.stack import LocalStack
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.errors import BadRequestError, NotFoundError, UnavailableError
from lensdff.shared.sim.camera import observe, test_views
from lensdff.shared.sim.scene import make_scene

pytestmark = pytest.mark.slow

DEMO_OBJECT = "water bottle"  # demo object; the test target below is a different one
TEST_OBJECTS = ["soup can", "sugar box", "plum"]


def _views(client: Client, scene: m.Scene, target: str, view_set: str = "test") -> list:
    reply = client.request(
        "evaluator",
        "observe",
        m.ObserveRequest(scene=scene, view_set=view_set, target=target),
        timeout_s=60,
    )
    assert isinstance(reply, m.ObserveReply)
    return reply.observations


def test_embed_text_answers_plain_json(client: Client) -> None:
    payload = json.dumps({"prompts": ["a red mug", "the handle of a mug"]}).encode()
    reply = client.request_bytes(
        "perception", "embed_text", payload, encoding="application/json", timeout_s=30
    )
    assert isinstance(reply, m.TextFeatures)
    assert reply.features.shape == (2, 384)
    np.testing.assert_allclose(np.linalg.norm(reply.features, axis=1), 1.0, atol=1e-4)


def test_observe_finds_the_prompted_object(client: Client) -> None:
    scene = scene_of(client, 2000, TEST_OBJECTS)
    (view, *_) = _views(client, scene, "soup can")
    reply = client.request(
        "perception",
        "perceive",
        m.PerceiveRequest(observation=view, prompt="the soup can"),
        timeout_s=60,
    )
    assert isinstance(reply, m.PerceiveReply)
    can = next(o for o in scene.objects if o.name == "soup can")
    centre = reply.cloud.points_world.mean(axis=0)
    # The cloud's centre lies within the can (radius ~3.4 cm), not on a neighbour.
    assert np.linalg.norm(centre[:2] - can.T_world_object[:2, 3]) < 0.05
    assert reply.cloud.features.dtype == np.float16 and reply.cloud.features.shape[1] == 384
    assert reply.mask.shape == view.depth_m.shape and reply.mask.sum() > 100
    assert reply.score == max(reply.candidate_scores)


def test_perception_bad_input_is_typed_and_it_keeps_serving(client: Client) -> None:
    scene = scene_of(client, 2000, TEST_OBJECTS)
    (view, *_) = _views(client, scene, "soup can")
    with pytest.raises(BadRequestError, match="prompt is empty"):
        client.request("perception", "perceive", m.PerceiveRequest(observation=view, prompt="  "))
    blank = view.model_copy(update={"depth_m": np.zeros_like(view.depth_m)})
    with pytest.raises(BadRequestError, match="depth"):
        client.request(
            "perception", "perceive", m.PerceiveRequest(observation=blank, prompt="a can")
        )
    assert isinstance(client.request("perception", "health"), m.Health)


def test_record_demo_then_grasp_a_novel_object(client: Client) -> None:
    demo_scene = scene_of(client, 1000, [DEMO_OBJECT])
    summary = record_demo(client, demo_scene, DEMO_OBJECT, "cylindrical", "a water bottle")
    listed = client.request("distill", "demos/list", m.DemoListRequest(primitive="cylindrical"))
    assert isinstance(listed, m.DemoList)
    assert summary.demo_id in {d.demo_id for d in listed.demos}
    got = client.request("distill", "demos/get", m.DemoGetRequest(demo_id=summary.demo_id))
    assert isinstance(got, m.DemoGetReply) and got.demo.object_name == DEMO_OBJECT

    scene = scene_of(client, 2000, TEST_OBJECTS)
    reply = client.request(
        "planner",
        "grasp",
        m.GraspRequest(
            prompt="the soup can",
            primitive="cylindrical",
            observations=_views(client, scene, "soup can"),
            num_grasps=4,
            table_z_m=scene.table_height_m,
        ),
        timeout_s=120,
    )
    assert isinstance(reply, m.GraspReply)
    assert len(reply.grasps) == 4 and reply.demo_id is not None and reply.view_index is not None
    energies = [g.energy for g in reply.grasps]
    assert energies == sorted(energies)
    for stage in ("perception", "alignment", "optimisation", "transport", "total"):
        assert stage in reply.timings_s
    timings = reply.timings_s
    assert timings["transport"] == timings["perception_transport"] + timings["distill_transport"]
    # The calls' time on the wire lies within the calls, beside the services' own time.
    assert 0 < timings["perception_transport"] <= timings["perception_call"] - timings["perception"]
    assert 0 < timings["distill_transport"] < timings["distill_call"]
    evaluated = client.request(
        "evaluator",
        "evaluate",
        m.EvaluateRequest(scene=scene, target="soup can", grasps=reply.grasps),
        timeout_s=120,
    )
    assert isinstance(evaluated, m.EvaluateReply) and len(evaluated.results) == 4

    # A named demo skips retrieval; an unknown one is a typed not_found.
    named = client.request(
        "planner",
        "grasp",
        m.GraspRequest(
            prompt="the soup can",
            primitive="cylindrical",
            observations=_views(client, scene, "soup can")[:1],
            num_grasps=1,
            demo_id=summary.demo_id,
            table_z_m=scene.table_height_m,
        ),
        timeout_s=120,
    )
    assert isinstance(named, m.GraspReply) and named.demo_id == summary.demo_id
    with pytest.raises(NotFoundError, match="no-such-demo"):
        client.request(
            "planner",
            "grasp",
            m.GraspRequest(
                prompt="the soup can",
                primitive="cylindrical",
                observations=_views(client, scene, "soup can")[:1],
                demo_id="no-such-demo",
            ),
            timeout_s=120,
        )


def test_demo_validation_tallies_are_stored_and_listed(client: Client) -> None:
    from lensdff.app.validation import jobs_for, store_tallies, validate_demos

    listed = client.request("distill", "demos/list", m.DemoListRequest(primitive="cylindrical"))
    assert isinstance(listed, m.DemoList)
    demo = next(d for d in listed.demos if d.object_name == DEMO_OBJECT)
    jobs = jobs_for([demo], layouts=(0,), num_grasps=1, min_grasps=0)
    seen = []
    tallies = validate_demos(
        client,
        [demo],
        num_grasps=1,
        layouts=(0,),
        min_grasps=0,
        progress=lambda t, held: seen.append(held),
    )
    tally = tallies[demo.demo_id]
    assert tally.targets == len(jobs) == len(seen) and tally.grasps == len(jobs)
    assert tally.held == sum(seen) and DEMO_OBJECT not in {j.spec.object_name for j in jobs}
    store_tallies(client, tallies)
    relisted = client.request("distill", "demos/list", m.DemoListRequest(primitive="cylindrical"))
    assert isinstance(relisted, m.DemoList)
    (stored,) = [d for d in relisted.demos if d.demo_id == demo.demo_id]
    assert (stored.validation_held, stored.validation_grasps) == (tally.held, tally.grasps)
    with pytest.raises(BadRequestError, match="held"):
        client.request_bytes(
            "distill",
            "demos/validation",
            json.dumps({"demo_id": demo.demo_id, "held": 5, "grasps": 2}).encode(),
            encoding="application/json",
        )


def test_grasp_without_a_demo_of_the_primitive_is_not_found(client: Client) -> None:
    scene = scene_of(client, 2000, TEST_OBJECTS)
    with pytest.raises(NotFoundError, match="no lumbrical demo"):
        client.request(
            "planner",
            "grasp",
            m.GraspRequest(
                prompt="the plum", primitive="lumbrical", observations=_views(client, scene, "plum")
            ),
            timeout_s=120,
        )


def test_grasp_names_perception_when_it_is_down(private_stack: LocalStack) -> None:
    private_stack.up(timeout_s=120)
    scene = make_scene(2000, TEST_OBJECTS, n_objects=3)
    views = observe(scene, test_views(scene, "plum")[:1])
    with private_stack.connect() as client:
        with pytest.raises(UnavailableError, match="perception"):
            client.request(
                "planner",
                "grasp",
                m.GraspRequest(prompt="the plum", primitive="tripod", observations=views),
                timeout_s=60,
            )
        assert isinstance(client.request("planner", "health"), m.Health)


def test_benchmark_runs_a_scene_and_writes_the_report(client: Client, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from lensdff.app.bench import run_benchmark
    from lensdff.app.figures import field_pictures, grasp_pictures
    from lensdff.app.plan import TEST_SCENES
    from lensdff.app.report import write_report

    # Needs the cylindrical demo recorded above; a target whose primitive has no demo comes
    # back as a typed not_found outcome, the others as evaluated grasps.
    result = run_benchmark(client, ("lensdff",), scenes=[TEST_SCENES[0]], num_grasps=2)
    by_target = {o.target: o for o in result.outcomes}
    assert set(by_target) == {"soup can", "sugar box", "plum"}
    can = by_target["soup can"]
    assert can.error is None and len(can.held_s) == 2 and can.best_grasp is not None
    for outcome in result.outcomes:
        assert (outcome.error is None) == (len(outcome.held_s) == 2)
        assert outcome.error is None or outcome.error.startswith("not_found")
    pictures = grasp_pictures(client, result, tmp_path)
    fields = field_pictures(client, result, tmp_path)
    assert 1 <= len(fields) <= 3 and all(p.stat().st_size > 20_000 for p in fields)
    report = write_report(result, tmp_path, pictures, fields, command="lensdff run").read_text()
    assert "| lensdff |" in report and 1 <= len(pictures) <= 3
    assert "![fields-2000-soup_can](fields-2000-soup_can.png)" in report
    # The success table parses: one row for the method, a percentage in every bucket.
    row = next(
        line
        for line in report.splitlines()
        if line.startswith("| lensdff | ") and "±" not in line and "LensDFF" not in line
    )
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert all(c.endswith(" %") and 0 <= float(c[:-2]) <= 100 for c in cells[1:5])
    page = (tmp_path / "index.html").read_text()
    assert 'src="fields-2000-soup_can.png"' in page and 'src="grasp-2000-soup_can.png"' in page


def _cli(stack: LocalStack, *args: str, timeout_s: float = 300):  # type: ignore[no-untyped-def]
    import os
    import subprocess
    import sys

    from lensdff.app.stack import stack_env

    return subprocess.run(
        [sys.executable, "-m", "lensdff.app.cli", *args],
        env={**os.environ, **stack_env(stack)},
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def test_demo_add_from_a_folder_of_views(client: Client, stack: LocalStack, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from PIL import Image

    scene = scene_of(client, 1001, ["apple"])
    views = _views(client, scene, "apple", view_set="demo")
    folder = tmp_path / "apple-demo"
    for index, view in enumerate(views):
        view_dir = folder / f"view_{index}"
        view_dir.mkdir(parents=True)
        Image.fromarray(view.rgb).save(view_dir / "rgb.png")
        np.save(view_dir / "depth.npy", view.depth_m)
        (view_dir / "camera.json").write_text(
            json.dumps({"K": view.K.tolist(), "T_world_camera": view.T_world_camera.tolist()})
        )
    apple = scene.objects[0].T_world_object[:3, 3]
    palm = np.eye(4)
    palm[:3, :3] = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]  # x down onto the apple, z along +x
    palm[:3, 3] = apple + [-0.07, 0.0, 0.12]
    (folder / "demo.json").write_text(
        json.dumps(
            {
                "object_name": "apple",
                "prompt": "an apple",
                "primitive": "tripod",
                "grasp": {"T_world_palm": palm.tolist(), "joints_target_rad": [0.3] * 15},
            }
        )
    )
    added = _cli(stack, "demo", "add", str(folder))
    assert added.returncode == 0, added.stdout + added.stderr
    demo_id = added.stdout.strip().splitlines()[-1].removeprefix("added ")
    listed = _cli(stack, "demo", "list", "--primitive", "tripod")
    assert demo_id in listed.stdout and "an apple" in listed.stdout
    (folder / "demo.json").write_text('{"object_name": "apple", "prompt": "an apple"}')
    refused = _cli(stack, "demo", "add", str(folder))
    assert refused.returncode != 0 and "lacks 'primitive'" in refused.stderr


def test_grasp_command_evaluates_and_draws_the_best(stack: LocalStack, tmp_path) -> None:  # type: ignore[no-untyped-def]
    picture = tmp_path / "best.png"
    run = _cli(
        stack,
        "grasp",
        "--scene",
        "2000",
        "--objects",
        ",".join(TEST_OBJECTS),
        "--target",
        "soup can",
        "--prompt",
        "the soup can",
        "--primitive",
        "cylindrical",
        "--num-grasps",
        "3",
        "--evaluate",
        "--render",
        str(picture),
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.count("held ") == 3 and "optimisation" in run.stdout
    assert picture.stat().st_size > 5000


def test_demo_defaults_records_what_the_store_lacks_and_keeps_the_cache(
    stack: LocalStack, client: Client, tmp_path
) -> None:
    """`lensdff demo defaults` is the one command for the default demo set: it records the
    specs the store lacks and skips the ones remembered as finding no holding grasp (here
    every spec, so it records nothing and says so)."""
    import inspect
    import os
    import subprocess
    import sys
    from pathlib import Path

    from lensdff.app import main_job
    from lensdff.app.failures import FAILURES_FILE, failure_key
    from lensdff.app.plan import demo_specs
    from lensdff.app.record import RecordSettings

    home = tmp_path / "home"
    home.mkdir()
    usable, backend = main_job.usable_demos(client)
    stored = {(d.object_name, d.primitive, d.prompt) for d in usable}
    timeout_s = inspect.signature(main_job.ensure_demos).parameters["timeout_s"].default
    settings = RecordSettings(timeout_s=timeout_s)
    remembered = {
        failure_key(spec, scene.seed, str(backend), settings): "no holding grasp (test)"
        for scene, spec in demo_specs()
        if (spec.object_name, spec.primitive, spec.prompt) not in stored
    }
    (home / FAILURES_FILE).write_text(json.dumps(remembered))
    script = Path(sys.executable).with_name("lensdff")
    env = {
        **os.environ,
        "LENSDFF_HOME": str(home),
        "LENSDFF_ZENOH_CONNECT": stack.endpoint,
        "LENSDFF_PREFIX": stack.prefix,
    }
    run = subprocess.run(
        [str(script), "demo", "defaults"], env=env, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert f"skipped {len(remembered)} demo specs that found no holding grasp" in run.stdout
    assert "nothing to record" in run.stdout
