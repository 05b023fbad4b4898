"""Distillation speed: test-time alignment (Eq. 1-3) and demo store add/get.

    python benchmarks/distill.py [--demo-points 5000] [--test-points 3000] [--dim 384]
                                 [--repeats 200] [--store-repeats 30]

Data are random but shaped like the real thing: unit-norm D-dimensional point features
that lean towards their prompt's language feature (cosine about 0.3, as pixel features do
towards a matching caption), float16 as stored and as sent on the wire; the demo and test
prompts are either similar (cosine 0.8, Eq. 2's `s >= tau` branch) or not (0.3, fused
branch), with tau = 0.6.

- `align_<mode>_<branch>_ms`: `domain.align` of the demo cloud and the test cloud
  (validation included), median over `--repeats` calls; `align_ms_median` is mode
  `lensdff` on the fused branch (the paper's 70 ms figure is this step).
- `fuse_ms`: `domain.fuse_views` of 4 views of demo-points / 4 points each, with
  cross-view pruning and 3 mm voxels (demo recording, not query time).
- `demo_add_ms` / `demo_get_ms`: `DemoStore.add` (one transaction, synchronous=FULL,
  fsync included) and `DemoStore.get` of a demo of that size in a temporary directory.
The last line is `align_ms_median=... demo_add_ms_median=... demo_get_ms_median=...`.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from functools import partial

import numpy as np
from lensdff.distill.domain import Cloud, align, fuse_views
from lensdff.distill.store import DemoRecord, DemoStore


def median_ms(step: Callable[[], object], repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def prompt_pair(rng: np.random.Generator, dim: int, cosine: float) -> tuple[np.ndarray, ...]:
    """Two unit vectors with the given cosine."""
    a = unit(rng.normal(size=dim))
    noise = rng.normal(size=dim)
    b_orth = unit(noise - (noise @ a) * a)
    return a, unit(cosine * a + np.sqrt(1 - cosine**2) * b_orth)


def object_cloud(
    rng: np.random.Generator, num_points: int, language: np.ndarray, lean: float = 0.3
) -> Cloud:
    """Points on a 4 cm sphere with features at cosine ~`lean` to `language`, float16."""
    dim = language.shape[0]
    noise = unit(rng.normal(size=(num_points, dim)))
    features = unit(lean * language + np.sqrt(1 - lean**2) * noise)
    normals = unit(rng.normal(size=(num_points, 3)))
    return Cloud(
        points_world=(0.04 * normals + np.array([0.5, 0.0, 0.8])).astype(np.float32),
        normals_world=normals,
        colors_rgb=rng.integers(0, 256, (num_points, 3), dtype=np.uint8),
        features=features.astype(np.float16),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo-points", type=int, default=5000)
    parser.add_argument("--test-points", type=int, default=3000)
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--store-repeats", type=int, default=30)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    tau = 0.6

    results: dict[str, float] = {}
    for branch, cosine in (("own", 0.8), ("fused", 0.3)):
        demo_language, test_language = prompt_pair(rng, args.dim, cosine)
        demo = object_cloud(rng, args.demo_points, demo_language)
        test = object_cloud(rng, args.test_points, test_language)
        for mode in ("none", "enhance", "lensdff"):
            pair = align(demo, demo_language, test, test_language, mode, tau)
            if mode == "lensdff":
                assert pair.branch == branch, (pair.branch, branch)
            results[f"align_{mode}_{pair.branch}_ms"] = median_ms(
                partial(align, demo, demo_language, test, test_language, mode, tau),
                args.repeats,
            )

    views = [
        object_cloud(rng, args.demo_points // 4, demo_language) for _ in range(4)
    ]  # same sphere: every point has support from the other views at 5 mm
    results["fuse_ms"] = median_ms(
        lambda: fuse_views(views, voxel_m=0.003, prune=True), max(3, args.store_repeats // 3), 1
    )

    demo = object_cloud(rng, args.demo_points, demo_language)
    record = DemoRecord(
        object_name="white mug",
        prompt="a white mug",
        primitive="cylindrical",
        backend="benchmark",
        points_world=demo.points_world,
        normals_world=demo.normals_world,
        colors_rgb=demo.colors_rgb,
        features=demo.features,
        language_feature=demo_language,
        grasp=rng.normal(size=24).astype(np.float32),
        grasp_joints_pre=np.zeros(15, np.float32),
        grasp_joints_target=np.full(15, 0.5, np.float32),
        grasp_feature=unit(rng.normal(size=args.dim)),
        view_index=(np.arange(args.demo_points) % 4).astype(np.int16),
    )
    with tempfile.TemporaryDirectory() as data_dir:
        store = DemoStore(data_dir, backend="benchmark", feature_dim=args.dim)
        ids: list[str] = []
        results["demo_add_ms"] = median_ms(
            lambda: ids.append(store.add(record).demo_id), args.store_repeats, warmup=2
        )
        position = iter(range(10**9))
        results["demo_get_ms"] = median_ms(
            lambda: store.get(ids[next(position) % len(ids)]), args.store_repeats, warmup=2
        )
        store.close()

    print(
        f"demo cloud {args.demo_points} x {args.dim}, test cloud {args.test_points} x "
        f"{args.dim}, float16 features; medians in ms"
    )
    for name, value in results.items():
        print(f"{name:28s} {value:8.2f}")
    print(
        f"align_ms_median={results['align_lensdff_fused_ms']:.2f} "
        f"demo_add_ms_median={results['demo_add_ms']:.2f} "
        f"demo_get_ms_median={results['demo_get_ms']:.2f}"
    )


if __name__ == "__main__":
    main()
