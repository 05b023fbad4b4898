"""The first real use of a freshly deployed stack, shared by the deployment tests.

Record one demo in simulation through the stack under test (evaluator scene and views,
perception, planner `sample`, evaluator trials, distill `demos/add`), then ask the planner
for grasps of a novel object and check the reply. Imported by
tests/deploy/test_compose_equivalent.py and tests/integration/test_two_routers.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lensdff.app.record import record_demo, scene_of
from lensdff.shared import messages as m
from lensdff.shared.client import Client


@dataclass(frozen=True)
class GraspCheck:
    """The demo and the novel object (the same pair as tests/integration/test_pipeline_live)."""

    demo_seed: int = 1000
    demo_object: str = "water bottle"
    demo_prompt: str = "a water bottle"
    primitive: str = "cylindrical"
    test_seed: int = 2000
    test_objects: tuple[str, ...] = ("soup can", "sugar box", "plum")
    target: str = "soup can"
    prompt: str = "the soup can"
    num_grasps: int = 3
    timeout_s: float = 120.0  # per request
    # Timings every lensdff `grasp` reply carries (seconds, measured by the planner).
    stages: tuple[str, ...] = (
        "perception",
        "perception_call",
        "distill_call",
        "alignment",
        "optimisation",
        "transport",
        "total",
    )


@dataclass(frozen=True)
class GraspOutcome:
    demo: m.DemoSummary
    reply: m.GraspReply


def record_then_grasp(client: Client, check: GraspCheck = GraspCheck()) -> GraspOutcome:
    """Record the demo into the (fresh, private) store, then grasp the novel object."""
    demo_scene = scene_of(client, check.demo_seed, [check.demo_object], timeout_s=check.timeout_s)
    demo = record_demo(client, demo_scene, check.demo_object, check.primitive, check.demo_prompt)
    listed = client.request("distill", "demos/list", m.DemoListRequest(), timeout_s=30)
    assert isinstance(listed, m.DemoList)
    # A private store holds exactly the demo just recorded, nothing from other runs.
    assert [d.demo_id for d in listed.demos] == [demo.demo_id], listed.demos

    scene = scene_of(client, check.test_seed, list(check.test_objects), timeout_s=check.timeout_s)
    observed = client.request(
        "evaluator",
        "observe",
        m.ObserveRequest(scene=scene, view_set="test", target=check.target),
        timeout_s=check.timeout_s,
    )
    assert isinstance(observed, m.ObserveReply) and observed.observations
    reply = client.request(
        "planner",
        "grasp",
        m.GraspRequest(
            prompt=check.prompt,
            primitive=check.primitive,  # type: ignore[arg-type]
            observations=observed.observations,
            num_grasps=check.num_grasps,
            table_z_m=scene.table_height_m,
        ),
        timeout_s=check.timeout_s,
    )
    assert isinstance(reply, m.GraspReply)
    assert len(reply.grasps) == check.num_grasps
    energies = [g.energy for g in reply.grasps]
    assert all(e is not None and np.isfinite(e) for e in energies), energies
    assert energies == sorted(energies), "grasps must come best (lowest energy) first"
    assert all(g.primitive == check.primitive for g in reply.grasps)
    assert reply.view_index is not None and 0 <= reply.view_index < len(observed.observations)
    assert reply.demo_id == demo.demo_id
    assert all(g.demo_id == demo.demo_id for g in reply.grasps)
    for stage in check.stages:
        assert stage in reply.timings_s and reply.timings_s[stage] > 0, (stage, reply.timings_s)
    return GraspOutcome(demo, reply)
