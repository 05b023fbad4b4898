"""Perception acceptance, end to end: the geometric segmenter + the embedded backend.

Held-out 3-object scenes (seeds below the training range), each target's first wrist
view at 640x480, exactly as the evaluator renders it. For each prompt the perception
path (`segment`: table plane, DBSCAN clusters, crop features, prompt scoring) picks one
cluster; a hit is IoU >= 0.5 with the target's ground-truth mask (the simulator's labels,
used for scoring only). A `not_found` counts as a miss.

- named: "the {name}", "a {colour} {name}"; paraphrase: held-out paraphrases never used in
  training (`lensdff.perception.training.HELD_OUT_PARAPHRASES`); absent: "the {name}" for
  every library category not in the scene, where the right answer is `not_found`;
- the library category check (`CategoryCheck`, on by default for this backend) is applied
  as the service applies it; a prompt it refuses would have been accepted by the
  threshold alone, so the figures without it are counted in the same pass;
- part awareness: held-out mugs and hammers, handle pixels vs the other part's pixels
  (`training.evaluate_backend`);
- speed: median per view of segmentation + features (the `segment` call), per stage.

    python benchmarks/perception.py [--scenes 30]

Last line: `select_acc_named=… select_acc_paraphrase=… absent_accepted=…
absent_accepted_no_check=… part_acc=… view_ms_median=…`.
"""

from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np
import torch
from lensdff.perception.config import DEFAULT_THRESHOLDS
from lensdff.perception.embedded import load_embedded_backend
from lensdff.perception.segment import segment
from lensdff.perception.service import library_category_check
from lensdff.perception.training import (
    TRAINING_SEED_MIN,
    article,
    evaluate_backend,
    held_out_prompts,
)
from lensdff.shared.errors import NotFoundError
from lensdff.shared.sim.camera import (
    render_ground_truth_mask,
    render_observation,
    test_views,
)
from lensdff.shared.sim.objects import default_library
from lensdff.shared.sim.scene import SceneError, build_world, direct_client, make_scene
from tqdm import tqdm

IOU_HIT = 0.5
PART_SEEDS = range(50001, 50021)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=30, help="held-out scenes (seeds 1..N)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument(
        "--threshold", type=float, default=DEFAULT_THRESHOLDS["embedded"], help="not-found below"
    )
    parser.add_argument(
        "--no-category-check", action="store_true", help="the cosine threshold alone"
    )
    args = parser.parse_args(argv)
    assert args.scenes < TRAINING_SEED_MIN
    torch.set_num_threads(args.threads)
    backend = load_embedded_backend()
    threshold = args.threshold
    library = default_library()
    check = None if args.no_category_check else library_category_check(backend)
    hits: dict[str, list[bool]] = {"named": [], "paraphrase": [], "absent": []}
    not_found = {"named": 0, "paraphrase": 0, "absent": 0}
    refused_by_check = {"named": 0, "paraphrase": 0, "absent": 0}
    view_ms: list[float] = []
    stages: dict[str, list[float]] = {}
    for seed in tqdm(range(1, args.scenes + 1), desc="held-out scenes", unit="scene"):
        try:
            scene = make_scene(seed, n_objects=3)
        except SceneError:
            continue
        with direct_client() as client_id:
            build_world(scene, client_id)
            for target in scene.objects:
                T_world_camera = test_views(scene, target.name)[0]
                view = render_observation(client_id, T_world_camera)
                truth = render_ground_truth_mask(client_id, T_world_camera).mask(target.name)
                if truth.sum() < 300:
                    continue  # not really in view
                colour = library.build(target.category, target.seed).colour_word
                prompts = {
                    "named": [
                        f"the {target.category}",
                        f"{article(colour)} {colour} {target.category}",
                    ],
                    "paraphrase": held_out_prompts(target.category, colour),
                    "absent": [
                        f"the {name}"
                        for name in library.names()
                        if name not in {item.category for item in scene.objects}
                    ],
                }
                for kind, texts in prompts.items():
                    for text, feature in zip(texts, backend.encode_text(texts), strict=True):
                        try:
                            found = segment(
                                view.rgb,
                                view.depth_m,
                                view.K,
                                view.T_world_camera,
                                feature,
                                backend,
                                threshold=threshold,
                                category_check=check,
                            )
                        except NotFoundError as error:
                            hits[kind].append(False)
                            not_found[kind] += 1
                            refused_by_check[kind] += "looks_like" in error.details
                            continue
                        if kind == "absent":  # here a hit is an accepted wrong object
                            hits[kind].append(True)
                            continue
                        hits[kind].append(iou(found.mask, truth) >= IOU_HIT)
                        if kind == "named" and text.startswith("the "):
                            view_ms.append(1000 * found.timings_s["total"])
                            for stage, seconds in found.timings_s.items():
                                stages.setdefault(stage, []).append(1000 * seconds)
    parts = evaluate_backend(backend, [], PART_SEEDS, show_progress=True)
    named = float(np.mean(hits["named"])) if hits["named"] else 0.0
    paraphrase = float(np.mean(hits["paraphrase"])) if hits["paraphrase"] else 0.0
    print(
        f"named-prompt selection:      {100 * named:.1f} % of {len(hits['named'])} prompts "
        f"({not_found['named']} not found at threshold {threshold})"
    )
    print(
        f"paraphrase selection:        {100 * paraphrase:.1f} % of {len(hits['paraphrase'])} "
        f"({not_found['paraphrase']} not found)"
    )
    absent = float(np.mean(hits["absent"])) if hits["absent"] else 0.0
    absent_no_check = (
        (sum(hits["absent"]) + refused_by_check["absent"]) / len(hits["absent"])
        if hits["absent"]
        else 0.0
    )
    print(
        f"absent object accepted:      {100 * absent:.1f} % of {len(hits['absent'])} prompts "
        f"(threshold alone: {100 * absent_no_check:.1f} %)"
    )
    print(
        "refused by the category check: "
        + ", ".join(f"{kind} {count}" for kind, count in refused_by_check.items())
        + ("" if check is not None else " (check off)")
    )
    print(
        f"part awareness:              {100 * parts['part_handle']:.1f} % of "
        f"{parts['part_trials']} objects {parts['part_by_category']}"
    )
    print(
        "median ms per stage: "
        + ", ".join(f"{stage} {statistics.median(v):.1f}" for stage, v in stages.items())
    )
    median_ms = statistics.median(view_ms) if view_ms else float("nan")
    print(f"absent_accepted={absent:.3f} absent_accepted_no_check={absent_no_check:.3f}")
    print(
        f"select_acc_named={named:.3f} select_acc_paraphrase={paraphrase:.3f} "
        f"part_acc={parts['part_handle']:.3f} view_ms_median={median_ms:.1f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
