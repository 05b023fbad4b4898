"""Successive-halving schedules against the whole batch, on the planner's own objective.

    python benchmarks/halving.py [--layouts 2] [--home DIR] [--schedule RUNGS:KEEP:PER_GRASP ...]

Each kept start is optimised exactly as in the whole batch (tests/planner/test_halving.py),
so a schedule can only lose by cutting a start that would have ended among the grasps
returned. This measures that on real planning problems: it starts a stack of its own (a
free port, its own prefix and run dir; the quick demo set recorded into `--home` where
missing), and for the demo scenes' objects with their demo specs' primitives at demo
layouts 2 and up (training objects; validation uses layouts 0 and 1; no test scene), it
asks perception and distill for the fields as a `grasp` request would, then plans the 10
grasps of a request in this process with every initial grasp optimised to the end
(`none`) and with each schedule, same seeds. Per schedule: how many of the returned 10 are
the whole batch's returned 10 (`overlap`), the mean energy of the returned 10 over the
whole batch's (`energy_ratio`, 1 = as good), and the median planning time.

Last line: `<schedule>_overlap=... <schedule>_energy_ratio=... <schedule>_s_median=...`
for each schedule, `none_s_median=... problems=...`.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from lensdff.app.main_job import ensure_demos
from lensdff.app.plan import DEMO_SCENES
from lensdff.app.record import scene_of
from lensdff.app.stack import LocalStack, free_port
from lensdff.planner.config import PlannerConfig
from lensdff.planner.grasp import demo_grasp_of, field_of, first_view, plan_grasps
from lensdff.planner.obstacles import obstacle_points
from lensdff.planner.optimize import DemoGrasp, PlannedGrasp
from lensdff.shared.client import Client
from lensdff.shared.errors import LensdffError
from lensdff.shared.grasping.features import FeatureField
from lensdff.shared.messages import (
    CLOUD_VOXEL_M,
    FieldReply,
    FieldRequest,
    GraspRequest,
    ObserveReply,
    ObserveRequest,
)
from tqdm import tqdm

FIRST_DEMO_LAYOUT = 2  # validation (app.validation) uses demo layouts 0 and 1
NUM_GRASPS = 10
TIMEOUT_S = 120.0
SCHEDULES = ("10,20,40:0.5:2", "20,40,80:0.5:2", "5,10,20,40:0.5:1")


@dataclass(frozen=True)
class Problem:
    name: str
    primitive: str
    demo_field: FeatureField
    demo_grasp: DemoGrasp
    test_field: FeatureField
    table_z: float
    obstacles: np.ndarray | None
    seed: int


def schedule_config(text: str) -> dict:
    rungs, keep, per_grasp = text.split(":")
    return {
        "halving_rungs": tuple(int(r) for r in rungs.split(",") if r),
        "halving_keep": float(keep),
        "survivors_per_grasp": int(per_grasp),
    }


def problems(client: Client, layouts: int) -> list[Problem]:
    """The planning problems of the demo scenes' targets, as a `grasp` request meets them."""

    def call(service, verb, message):  # noqa: ANN001, ANN202
        return client.request(service, verb, message, timeout_s=TIMEOUT_S)

    found = []
    for k in range(layouts):
        layout = FIRST_DEMO_LAYOUT + k
        for demo_scene in DEMO_SCENES:
            seed = demo_scene.seed + 100 * layout
            scene = scene_of(client, seed, list(demo_scene.objects))
            for spec in demo_scene.demos:
                views = call(
                    "evaluator",
                    "observe",
                    ObserveRequest(scene=scene, view_set="test", target=spec.object_name),
                )
                assert isinstance(views, ObserveReply)
                request = GraspRequest(
                    prompt=spec.prompt,
                    primitive=spec.primitive,  # type: ignore[arg-type]
                    observations=views.observations,
                    num_grasps=NUM_GRASPS,
                    seed=seed,
                    table_z_m=scene.table_height_m,
                )
                try:
                    perceived, index, _ = first_view(request, call, 32, {})
                    reply = call(
                        "distill",
                        "field",
                        FieldRequest(
                            primitive=spec.primitive,
                            backend=perceived.backend,
                            test_views=[perceived.cloud],
                            test_language_feature=perceived.language_feature,
                            voxel_m=CLOUD_VOXEL_M,
                        ),
                    )
                except LensdffError as error:
                    print(f"skipped {spec.object_name}/{spec.primitive}: {error.code}", flush=True)
                    continue
                assert isinstance(reply, FieldReply)
                found.append(
                    Problem(
                        f"{layout}/{spec.object_name}/{spec.primitive}",
                        spec.primitive,
                        field_of(reply.demo_field, "demo"),
                        demo_grasp_of(reply.demo_grasp),
                        field_of(reply.test_field, "test"),
                        scene.table_height_m,
                        obstacle_points(
                            request.observations[index],
                            perceived.cloud.points_world,
                            scene.table_height_m,
                        ),
                        seed,
                    )
                )
    return found


def plan(problem: Problem, config: PlannerConfig) -> tuple[list[PlannedGrasp], float]:
    started = time.perf_counter()
    grasps = plan_grasps(
        problem.demo_field,
        problem.demo_grasp,
        problem.test_field,
        problem.primitive,
        NUM_GRASPS,
        replace(config, seed=problem.seed),
        table_z=problem.table_z,
        scene_points=problem.obstacles,
    )
    return grasps, time.perf_counter() - started


def overlap(grasps: list[PlannedGrasp], reference: list[PlannedGrasp]) -> int:
    """How many of `grasps` are grasps of `reference` (the same pose within 0.1 mm)."""
    poses = np.stack([g.T_world_palm for g in reference])
    return sum(bool(np.abs(poses - g.T_world_palm).max(axis=(1, 2)).min() < 1e-4) for g in grasps)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", type=int, default=2, help="demo layouts 2..N+1")
    parser.add_argument("--home", type=Path, default=None, help="LENSDFF_HOME of the demo store")
    parser.add_argument("--schedule", action="append", default=None, help="RUNGS:KEEP:PER_GRASP")
    args = parser.parse_args(argv)
    schedules = args.schedule or list(SCHEDULES)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the stack on SIGTERM too
    import torch

    torch.set_num_threads(1)  # a planner worker's threads on 2 cores with 2 workers
    run_dir = Path(tempfile.mkdtemp(prefix="lensdff-halving-"))
    home = args.home or run_dir / "home"
    stack = LocalStack(
        run_dir, port=free_port(), prefix=f"halving-{os.getpid()}", env={"LENSDFF_HOME": str(home)}
    )
    try:
        stack.up(timeout_s=300.0)
        with stack.connect() as client:
            primitives = {d.primitive for s in DEMO_SCENES for d in s.demos}
            for note in ensure_demos(client, full=False, primitives=primitives):
                print(note, flush=True)
            found = problems(client, args.layouts)
    finally:
        stack.down()
    base = replace(PlannerConfig(), halving_rungs=())
    configs = {"none": base} | {s: replace(base, **schedule_config(s)) for s in schedules}
    overlaps: dict[str, list[int]] = {s: [] for s in schedules}
    ratios: dict[str, list[float]] = {s: [] for s in schedules}
    times: dict[str, list[float]] = {name: [] for name in configs}
    for problem in tqdm(found, desc="planning", unit="problem"):
        reference, seconds = plan(problem, configs["none"])
        times["none"].append(seconds)
        reference_energy = float(np.mean([g.energy for g in reference]))
        for schedule in schedules:
            grasps, seconds = plan(problem, configs[schedule])
            times[schedule].append(seconds)
            overlaps[schedule].append(overlap(grasps, reference))
            ratios[schedule].append(float(np.mean([g.energy for g in grasps])) / reference_energy)
    print(f"{len(found)} problems; returned grasps {NUM_GRASPS} each")
    fields = []
    for schedule in schedules:
        o, r, t = overlaps[schedule], ratios[schedule], times[schedule]
        print(
            f"{schedule}: overlap mean {np.mean(o):.2f} of {NUM_GRASPS} (min {min(o)}), "
            f"energy ratio median {statistics.median(r):.4f} (max {max(r):.4f}), "
            f"time median {statistics.median(t):.3f} s"
        )
        fields += [
            f"{schedule}_overlap={np.mean(o):.2f}",
            f"{schedule}_energy_ratio={statistics.median(r):.4f}",
            f"{schedule}_s_median={statistics.median(t):.3f}",
        ]
    print(
        " ".join(
            [
                *fields,
                f"none_s_median={statistics.median(times['none']):.3f}",
                f"problems={len(found)}",
            ]
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
