"""Prompted segmentation speed per 640x480 view, per stage, with the default (embedded) backend.

    python benchmarks/segmentation.py [--views 10] [--repeats 3] [--random-weights]

Views: the first test view (`test_views`) of 3-object scenes with seeds 1..`--views`, all
below the embedded backend's training seeds (`TRAINING_SEED_MIN`), rendered at 640x480
with ideal depth; rendering is not timed. The prompt is "a <category>" of the scene's
first object. Each view is segmented `--repeats` times (views interleaved, after one
warm-up pass); every figure is the median over all runs, milliseconds.

Stages (`Segmentation.timings_s`): validate, backproject, flying (edge filter), plane,
cluster, masks (full-resolution masks and refinement), encode (the backend's crop
encoder: the only non-geometric stage), pool (feature sampling + scoring), normals.
`geometric_ms` is the total less `encode`. The threshold is set to -inf so that every view
returns and is timed; this measures speed, not whether the right object won.

Backend: the embedded backend from its shipped weights. Without them, `--random-weights`
times an untrained `CropEncoder` of the same architecture (same cost, meaningless scores);
the script says which it used, and the machine's load average. The last line is
`segment_ms_median=...`.
"""

from __future__ import annotations

import argparse
import os
import statistics
from collections import defaultdict

import numpy as np
import torch
from lensdff.perception.embedded import (
    DEFAULT_WEIGHTS_PATH,
    CropEncoder,
    EmbeddedBackend,
    EncoderArchitecture,
    load_embedded_backend,
    load_text_model,
)
from lensdff.perception.evaluation import TRAINING_SEED_MIN
from lensdff.perception.segment import segment
from lensdff.shared.messages import Observation
from lensdff.shared.sim import (
    build_world,
    direct_client,
    make_scene,
    render_observation,
    test_views,
)

STAGES = (
    "validate",
    "backproject",
    "flying",
    "plane",
    "cluster",
    "masks",
    "encode",
    "pool",
    "normals",
)


def held_out_views(n_views: int) -> list[tuple[Observation, str]]:
    """(observation, prompt) for scenes 1..n_views, the first test view of each."""
    out = []
    for seed in range(1, n_views + 1):
        assert seed < TRAINING_SEED_MIN
        scene = make_scene(seed=seed)
        with direct_client() as client:
            build_world(scene, client)
            observation = render_observation(client, test_views(scene)[0])
        out.append((observation, f"a {scene.objects[0].category}"))
    return out


def backend_for(random_weights: bool) -> tuple[EmbeddedBackend, str]:
    if DEFAULT_WEIGHTS_PATH.exists():
        return load_embedded_backend(), f"embedded, shipped weights {DEFAULT_WEIGHTS_PATH.name}"
    if not random_weights:
        raise SystemExit(
            f"no shipped weights at {DEFAULT_WEIGHTS_PATH}; pass --random-weights to time an "
            "untrained encoder of the same architecture"
        )
    torch.manual_seed(0)
    encoder = CropEncoder(EncoderArchitecture())
    return EmbeddedBackend(encoder, load_text_model()), "embedded architecture, UNTRAINED weights"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--random-weights", action="store_true")
    parser.add_argument("--torch-threads", type=int, default=None, help="default: torch's own")
    args = parser.parse_args()
    if args.torch_threads is not None:
        torch.set_num_threads(args.torch_threads)

    backend, which = backend_for(args.random_weights)
    views = held_out_views(args.views)
    prompts = backend.encode_text([prompt for _, prompt in views])
    print(f"backend: {which}; torch threads {torch.get_num_threads()}; {len(views)} views 640x480")

    def run_once(k: int) -> dict[str, float]:
        o = views[k][0]
        result = segment(
            o.rgb, o.depth_m, o.K, o.T_world_camera, prompts[k], backend, threshold=-np.inf
        )
        return result.timings_s | {"n_candidates": len(result.scores)}

    for k in range(len(views)):  # warm-up
        run_once(k)
    load_before = os.getloadavg()[0]
    samples: dict[str, list[float]] = defaultdict(list)
    for _ in range(args.repeats):
        for k in range(len(views)):
            timings = run_once(k)
            for stage in STAGES:
                samples[stage].append(1e3 * timings.get(stage, 0.0))
            samples["total"].append(1e3 * timings["total"])
            samples["geometric"].append(1e3 * (timings["total"] - timings["encode"]))
            samples["candidates"].append(timings["n_candidates"])

    # Other processes on a shared machine inflate every figure: say how busy it was.
    print(f"load average (1 min) before {load_before:.1f}, after {os.getloadavg()[0]:.1f}")
    print(f"{'stage':<12} {'median_ms':>10} {'p90_ms':>8}")
    for stage in (*STAGES, "geometric", "total"):
        values = samples[stage]
        print(f"{stage:<12} {statistics.median(values):>10.1f} {np.percentile(values, 90):>8.1f}")
    print(f"candidates per view, median {statistics.median(samples['candidates']):.0f}")
    print(
        f"geometric_ms_median={statistics.median(samples['geometric']):.1f} "
        f"encode_ms_median={statistics.median(samples['encode']):.1f}"
    )
    print(f"segment_ms_median={statistics.median(samples['total']):.1f}")


if __name__ == "__main__":
    main()
