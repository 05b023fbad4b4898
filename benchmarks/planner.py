"""Planner benchmark: `optimize` on the paper's batch against a plain dense implementation.

    .venv/bin/python benchmarks/planner.py [--repeats 5] [--dense-iterations 20]

- optimize: the paper's batch, 10 initial grasps x 300 iterations (`PAPER_ITERATIONS`;
  the service's own default is 150 iterations for 8 times the grasps), otherwise the
  defaults (rank-one fields, KD-tree neighbours, FK table, the collision penalty against
  the table at z = 0) on a 3,000-point test cloud (a can of synthetic height-based
  scalars, D = 384), median wall time of `--repeats` calls after one warm-up; the
  same without the collision penalty (the paper's energy); and the same with the points
  of two other objects beside the can as obstacles (what a `grasp` request adds from
  the view, `OBSTACLE_POINTS` of them).
- optimize on raw features (the `none` ablation's path): the same can with full-rank
  D = 384 features (the rank-one ones plus noise), same defaults, median of `--repeats`.
- dense baseline (as SparseDFF): every cloud point weighted by inverse distance for every
  hand point, full D = 384 features, forward kinematics at every step, same hand points,
  same energy and Adam; timed over `--dense-iterations` iterations and scaled to 300.

Grasp success over the live stack is not here: `benchmarks/grasp.py` (the planner's
settings against each other) and `lensdff run` (optimised grasps against the sampler's).

The last line is machine-readable: `optimize_s_median=... dense_s_median=...
speedup_vs_dense=...`; the line before it `optimize_raw_s_median=...
optimize_no_collision_s_median=... optimize_obstacles_s_median=...`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import replace

import numpy as np
import torch
from lensdff.planner.config import PlannerConfig
from lensdff.planner.energy import dense_energy
from lensdff.planner.hand_points import HandPoints
from lensdff.planner.optimize import DemoGrasp, optimize
from lensdff.planner.sampler import sample_grasps
from lensdff.shared.grasping.features import FeatureField
from lensdff.shared.hand.grasp import matrix_from_rotation_6d, rotation_6d_from_matrix
from lensdff.shared.hand.primitives import joints_from_command

FEATURE_DIM = 384
PAPER_ITERATIONS = 300  # the paper's optimisation length, which the target names
CLOUD_POINTS = 3000
OBSTACLE_POINTS = 3000


def can_field(count: int = CLOUD_POINTS, seed: int = 0) -> FeatureField:
    """An upright can (radius 33 mm, height 100 mm) on z = 0, rank-one height scalars."""
    rng = np.random.default_rng(seed)
    side = int(count * 0.8)
    angle = rng.uniform(0.0, 2 * np.pi, side)
    height = rng.uniform(0.0, 0.10, side)
    radial = np.stack([np.cos(angle), np.sin(angle), np.zeros(side)], axis=1)
    top = count - side
    r = 0.033 * np.sqrt(rng.uniform(0.0, 1.0, top))
    a = rng.uniform(0.0, 2 * np.pi, top)
    points = np.concatenate(
        [
            radial * 0.033 + np.stack([0 * height, 0 * height, height], axis=1),
            np.stack([r * np.cos(a), r * np.sin(a), np.full(top, 0.10)], axis=1),
        ]
    )
    normals = np.concatenate([radial, np.tile([0.0, 0.0, 1.0], (top, 1))])
    direction = rng.normal(size=FEATURE_DIM).astype(np.float32)
    direction /= np.linalg.norm(direction)
    scalars = (0.2 + 8.0 * points[:, 2]).astype(np.float32)
    return FeatureField(points, normals, scalars=scalars, direction=direction)


def neighbour_points(count: int = OBSTACLE_POINTS, seed: int = 2) -> np.ndarray:
    """(count, 3) world points of two boxes standing on z = 0 beside the can, 5 cm from
    its side: obstacles for the collision penalty."""
    rng = np.random.default_rng(seed)
    half = count // 2
    right = rng.uniform([0.08, -0.05, 0.0], [0.14, 0.05, 0.12], (half, 3))
    left = rng.uniform([-0.15, -0.05, 0.0], [-0.09, 0.05, 0.08], (count - half, 3))
    return np.concatenate([right, left])


def can_wrap_demo() -> DemoGrasp:
    """The known-good wrap of tests/grasps.py around the can's axis at 5 cm height."""
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
    z = np.cross(x, y)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = np.array([0.0, 0.0, 0.05]) - 0.036 * x - 0.055 * z
    joints = np.zeros(15)
    joints[0:3] = 0.25, 1.4, 1.1
    for finger in range(1, 5):
        joints[3 * finger + 1 : 3 * finger + 3] = 1.3, 1.0
    return DemoGrasp(T, joints, "cylindrical")


def raw_feature_field(field: FeatureField, seed: int = 1) -> FeatureField:
    """`field`'s features made full-rank (N, D): what perception gives before alignment."""
    rng = np.random.default_rng(seed)
    features = field.dense_features() + 0.05 * rng.normal(size=(field.num_points, FEATURE_DIM))
    return FeatureField(field.points, field.normals, features=features.astype(np.float32))


def time_optimize(
    field: FeatureField,
    demo: DemoGrasp,
    config: PlannerConfig,
    repeats: int,
    scene_points: np.ndarray | None = None,
) -> list:
    call = dict(table_z=0.0, scene_points=scene_points)
    optimize(field, demo, field, "cylindrical", config, **call)  # warm-up (caches)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        optimize(field, demo, field, "cylindrical", config, **call)
        times.append(time.perf_counter() - start)
    return times


def time_neighbour_search(
    field: FeatureField, demo: DemoGrasp, config: PlannerConfig
) -> tuple[float, float]:
    """(seconds in the neighbour search, seconds of the whole `optimize`) of one call: the
    search and what is cached with it (`optimize.search_neighbours`, every `refresh_every`
    iterations), timed by wrapping it."""
    from lensdff.planner import optimize as module

    spent = [0.0]
    original = module.search_neighbours

    def timed(objective, points_planes):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        result = original(objective, points_planes)
        spent[0] += time.perf_counter() - start
        return result

    module.search_neighbours = timed
    try:
        start = time.perf_counter()
        optimize(field, demo, field, "cylindrical", config, table_z=0.0)
        total = time.perf_counter() - start
    finally:
        module.search_neighbours = original
    return spent[0], total


def time_dense(
    field: FeatureField, demo: DemoGrasp, config: PlannerConfig, iterations: int
) -> float:
    """Seconds per iteration of the dense SparseDFF-style loop (module docstring)."""
    hand = HandPoints(PlannerConfig(fk_table_steps=None), "cylindrical")
    points = torch.as_tensor(field.points)
    features = torch.as_tensor(field.dense_features())  # (N, D)
    eps, background = config.features.eps_m, 0.0

    def read(query: torch.Tensor) -> torch.Tensor:  # (B, M, 3) -> (B, M, D)
        inverse = 1.0 / (torch.cdist(query, points[None].expand(len(query), -1, -1)) + eps)
        weights = inverse / (inverse.sum(-1, keepdim=True) + background)
        return weights @ features

    with torch.no_grad():
        demo_features = read(
            hand.world_fk(
                torch.as_tensor(demo.joints[None], dtype=torch.float32),
                torch.as_tensor(demo.T_world_palm[None], dtype=torch.float32),
            )
        )[0]
    initial = sample_grasps(
        field.points, field.normals, "cylindrical", config.n_init, 0, table_z=0.0
    )
    T0 = torch.as_tensor(initial.T_world_palm, dtype=torch.float32)
    translation = T0[:, :3, 3].clone().requires_grad_(True)
    rotation_6d = rotation_6d_from_matrix(T0[:, :3, :3]).clone().requires_grad_(True)
    command = torch.as_tensor(initial.command, dtype=torch.float32).requires_grad_(True)
    optimiser = torch.optim.Adam([translation, rotation_6d, command], lr=config.lr)
    start = time.perf_counter()
    for _ in range(iterations):
        rotation = matrix_from_rotation_6d(rotation_6d)
        T = torch.cat([rotation, translation[..., None]], -1)
        T = torch.cat([T, torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(len(T), 1, 4)], 1)
        joints = joints_from_command("cylindrical", command)
        e_feat = dense_energy(demo_features, read(hand.world_fk(joints, T)))
        e_norm = 1.0 - (rotation[:, :, 0] * T0[:, :3, 0]).sum(-1)
        optimiser.zero_grad()
        (e_feat + config.lambda_norm * e_norm).sum().backward()
        optimiser.step()
        with torch.no_grad():
            command.clamp_(0.0, 1.0)
    return (time.perf_counter() - start) / iterations


def measurements(repeats: int, dense_iterations: int) -> dict[str, float]:
    """The timing figures; a function for the held-3 s figures goes beside this one."""
    field, demo = can_field(), can_wrap_demo()
    config = PlannerConfig(n_init=10, iterations=PAPER_ITERATIONS)
    times = time_optimize(field, demo, config, repeats)
    paper_times = time_optimize(field, demo, replace(config, use_collision=False), repeats)
    raw_times = time_optimize(raw_feature_field(field), demo, config, repeats)
    obstacle_times = time_optimize(field, demo, config, repeats, neighbour_points())
    dense_per_iteration = time_dense(field, demo, config, dense_iterations)
    optimize_s = statistics.median(times)
    dense_s = dense_per_iteration * config.iterations
    batch = f"{config.n_init} x {config.iterations}"
    print(
        f"optimize ({batch}, rank-one, k={config.features.k}): "
        + ", ".join(f"{t:.3f}" for t in times)
        + " s"
    )
    print(
        f"optimize ({batch}, rank-one, without the collision penalty: the paper's energy): "
        + ", ".join(f"{t:.3f}" for t in paper_times)
        + " s"
    )
    print(
        f"optimize ({batch}, raw D={FEATURE_DIM} features): "
        + ", ".join(f"{t:.3f}" for t in raw_times)
        + " s"
    )
    print(
        f"optimize ({batch}, rank-one, {OBSTACLE_POINTS} obstacle points of other objects): "
        + ", ".join(f"{t:.3f}" for t in obstacle_times)
        + " s"
    )
    print(f"dense baseline: {dense_per_iteration * 1e3:.1f} ms/iteration over {dense_iterations}")
    search, whole = time_neighbour_search(field, demo, config)
    print(
        f"neighbour search (every {config.features.refresh_every} iterations, k="
        f"{config.features.k}): {search:.3f} s of {whole:.3f} s ({100 * search / whole:.1f} %)"
    )
    print(
        f"optimize_raw_s_median={statistics.median(raw_times):.3f} "
        f"optimize_no_collision_s_median={statistics.median(paper_times):.3f} "
        f"optimize_obstacles_s_median={statistics.median(obstacle_times):.3f}"
    )
    return {
        "optimize_s_median": optimize_s,
        "dense_s_median": dense_s,
        "speedup_vs_dense": dense_s / optimize_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dense-iterations", type=int, default=20)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (a planner worker's on 2 cores)",
    )
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    torch.set_num_threads(args.threads)
    print(f"cpus={os.cpu_count()} load_1min={load:.1f} torch_threads={args.threads}")
    figures = measurements(args.repeats, args.dense_iterations)
    print(" ".join(f"{name}={value:.3f}" for name, value in figures.items()))


if __name__ == "__main__":
    main()
