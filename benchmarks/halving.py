"""Successive-halving schedules against the whole batch, on the planner's own objective.

    python benchmarks/halving.py [--layouts 2] [--home DIR]

Each kept start is optimised exactly as in the whole batch (tests/planner/test_halving.py):
a schedule can only lose by cutting a start that would have ended among the grasps
returned. So one traced run of the whole batch per problem tells what any schedule
returns: the key a cut orders by (`optimize.cut_key`) is recorded for every start at every
candidate rung, and each schedule's cuts are replayed on those keys.

Problems: it starts a stack of its own (a free port, its own prefix and run dir; the quick
demo set recorded into `--home` where missing) and, for the demo scenes' objects with
their demo specs' primitives at demo layouts 2 and up (training objects; validation uses
layouts 0 and 1; no test scene), asks perception and distill for the fields as a `grasp`
request would; then plans a request's 10 grasps in this process (160 starts, 150
iterations, the shipped settings otherwise, 1 torch thread).

Per schedule: the mean energy of the 10 it returns over the whole batch's 10 (median over
problems; 1 = as good), how many of its 10 are the whole batch's, and its estimated time
as a share of the whole batch's (per-iteration cost of each batch size measured here).

Last line: `best=<schedule> best_energy_ratio=... best_time_share=... problems=...`, the
schedule of lowest median energy ratio with a time share at most `--max-time-share`.
"""

from __future__ import annotations

import argparse
import math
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
import torch
from lensdff.app.main_job import ensure_demos
from lensdff.app.plan import DEMO_SCENES
from lensdff.app.record import scene_of
from lensdff.app.stack import LocalStack, free_port
from lensdff.planner.config import PlannerConfig
from lensdff.planner.grasp import demo_grasp_of, field_of, first_view
from lensdff.planner.obstacles import obstacle_points
from lensdff.planner.optimize import DemoGrasp, PlannedGrasp, cut_key, optimize, palm_pose
from lensdff.planner.ranking import energy_ranked, ranked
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


CANDIDATE_RUNGS = (5, 10, 15, 20, 25, 30, 40, 50, 60, 80, 100)
RUNG_SETS = (
    (5, 10, 20, 40), (10, 20, 40), (10, 20), (10, 30, 60), (15, 30, 60), (20, 40),
    (20, 40, 80), (20, 50), (25, 50, 100), (30, 60), (40, 80),
)  # fmt: skip
KEEPS = (0.5, 0.25)
SURVIVORS_PER_GRASP = (2, 3)


@dataclass
class Trace:
    """One whole-batch run: each start's cut key at the candidate rungs, its grasp."""

    keys: dict[int, np.ndarray]  # rung -> (B,) float64
    grasps: list[PlannedGrasp]  # (B,) in batch order


def traced(problem: Problem, config: PlannerConfig) -> Trace:
    keys: dict[int, np.ndarray] = {}
    poses: list[np.ndarray] = []

    def observe(iteration: int, objective, state) -> None:  # noqa: ANN001
        if iteration in CANDIDATE_RUNGS:
            keys[iteration] = cut_key(objective, state).cpu().numpy()
        if iteration == config.iterations:
            poses.append(palm_pose(state, config.translation_scale_m).detach().cpu().numpy())

    ranked_by_energy = optimize(
        problem.demo_field,
        problem.demo_grasp,
        problem.test_field,
        problem.primitive,
        replace(config, n_init=NUM_GRASPS * config.initial_per_grasp, seed=problem.seed),
        problem.table_z,
        problem.obstacles,
        observer=observe,
    )
    # Back into batch order: each grasp's pose is its start's final pose (the nearest
    # start not taken yet, should two have met).
    final = poses[0]
    free = np.ones(len(final), dtype=bool)
    grasps: list[PlannedGrasp] = [None] * len(final)  # type: ignore[list-item]
    for grasp in ranked_by_energy:
        gaps = np.abs(final - grasp.T_world_palm).max(axis=(1, 2))
        index = int(np.argmin(np.where(free, gaps, np.inf)))
        free[index] = False
        grasps[index] = grasp
    return Trace(keys, grasps)


def replay(trace: Trace, rungs: tuple[int, ...], keep: float, survivors: int) -> np.ndarray:
    """The batch indices a schedule optimises to the end, and (B,) per-phase batch sizes."""
    alive = np.arange(len(trace.grasps))
    for rung in rungs:
        count = max(survivors, math.ceil(keep * len(alive)))
        if count < len(alive):
            order = np.argsort(trace.keys[rung][alive], kind="stable")
            alive = np.sort(alive[order[:count]])
    return alive


def batch_sizes(size: int, iterations: int, rungs: tuple[int, ...], keep: float, survivors: int):
    """(iterations,) the batch size at each iteration of a schedule."""
    sizes, current = [], size
    for iteration in range(iterations):
        if iteration in rungs:
            current = min(current, max(survivors, math.ceil(keep * current)))
        sizes.append(current)
    return sizes


def iteration_costs(problem: Problem, config: PlannerConfig, sizes: set[int]) -> dict[int, float]:
    """Seconds per iteration of a batch of each size (median of 3 short runs)."""
    costs = {}
    for size in sorted(sizes):
        runs = []
        for _ in range(3):
            started = time.perf_counter()
            optimize(
                problem.demo_field, problem.demo_grasp, problem.test_field, problem.primitive,
                replace(config, n_init=size, iterations=30, seed=problem.seed),
                problem.table_z, problem.obstacles,
            )  # fmt: skip
            runs.append((time.perf_counter() - started) / 30)
        costs[size] = statistics.median(runs)
    return costs


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", type=int, default=2, help="demo layouts 2..N+1")
    parser.add_argument("--home", type=Path, default=None, help="LENSDFF_HOME of the demo store")
    parser.add_argument("--max-time-share", type=float, default=0.36)
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the stack on SIGTERM too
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
    config = replace(PlannerConfig(), halving_rungs=())
    traces = [traced(p, config) for p in tqdm(found, desc="tracing", unit="problem")]
    size = NUM_GRASPS * config.initial_per_grasp
    schedules = [
        (rungs, keep, per_grasp)
        for rungs in RUNG_SETS
        for keep in KEEPS
        for per_grasp in SURVIVORS_PER_GRASP
    ]
    plans = {
        s: batch_sizes(size, config.iterations, s[0], s[1], NUM_GRASPS * s[2]) for s in schedules
    }
    costs = iteration_costs(
        found[0], config, {b for sizes in plans.values() for b in sizes} | {size}
    )
    whole_time = config.iterations * costs[size]
    rows = []
    for schedule in schedules:
        rungs, keep, per_grasp = schedule
        ratios, overlaps = [], []
        for problem, trace in zip(found, traces, strict=True):
            # As plan_grasps orders them: by energy, then the ranking rules.
            reference = ranked(energy_ranked(trace.grasps), config, problem.table_z)[:NUM_GRASPS]
            alive = replay(trace, rungs, keep, NUM_GRASPS * per_grasp)
            survivors = energy_ranked([trace.grasps[i] for i in alive])
            returned = ranked(survivors, config, problem.table_z)[:NUM_GRASPS]
            ratios.append(
                np.mean([g.energy for g in returned]) / np.mean([g.energy for g in reference])
            )
            overlaps.append(len({id(g) for g in returned} & {id(g) for g in reference}))
        share = sum(costs[b] for b in plans[schedule]) / whole_time
        name = f"{','.join(map(str, rungs))}:{keep:g}:{per_grasp}"
        rows.append((name, float(statistics.median(ratios)), float(np.mean(overlaps)), share))
    print(f"{len(found)} problems; per-iteration cost by batch size (s): "
          + ", ".join(f"{b}: {c * 1e3:.1f} ms" for b, c in sorted(costs.items())))  # fmt: skip
    print("schedule (rungs:keep:per grasp) | energy ratio (median) | overlap of 10 | time share")
    for name, ratio, shared, share in sorted(rows, key=lambda row: row[3]):
        print(f"{name:>22} | {ratio:.4f} | {shared:.2f} | {share:.3f}")
    eligible = [row for row in rows if row[3] <= args.max_time_share]
    best = min(eligible, key=lambda row: row[1])
    print(
        f"best={best[0]} best_energy_ratio={best[1]:.4f} best_overlap={best[2]:.2f} "
        f"best_time_share={best[3]:.3f} problems={len(found)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
