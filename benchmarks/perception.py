"""Perception acceptance, end to end: the geometric segmenter + the embedded backend.

Held-out 3-object scenes (seeds below the training range), each target's first wrist
view at 640x480, exactly as the evaluator renders it. For each prompt the perception
path (`segment`: table plane, DBSCAN clusters, crop features, prompt scoring) picks one
cluster; a hit is IoU >= 0.5 with the target's ground-truth mask (the simulator's labels,
used for scoring only). A `not_found` counts as a miss.

The trials are those of the one perception evaluation
(`lensdff.perception.evaluation.evaluate_perception` with `SegmentSelection`):

- named: "the {name}", "a {colour} {name}"; paraphrase: held-out paraphrases never used in
  training (`lensdff.perception.evaluation.HELD_OUT_PARAPHRASES`); absent: "the {name}" for
  every category of the model's trained vocabulary not in the scene, where the right
  answer is `not_found`;
- the category check (`CategoryCheck` over the trained vocabulary, on by default for this
  backend) is applied as the service applies it; a prompt it refuses would have been
  accepted by the threshold alone, so the figures without it are counted in the same pass;
- part awareness: held-out mugs and hammers, handle pixels vs the other part's pixels
  (`lensdff.perception.evaluation.part_awareness`);
- speed: median per view of segmentation + features (the `segment` call), per stage.

    python benchmarks/perception.py [--scenes 30]

Last line: `select_acc_named=… select_acc_paraphrase=… absent_accepted=…
absent_accepted_no_check=… part_acc=… view_ms_median=…`.

    python benchmarks/perception.py --heldout 80

adds to the run above the "held_out" categories, which are for reporting only
(docs/perception.md): in the first N held-out scenes (`HELD_OUT_SCENE_SEEDS`, a held-out
object among two train ones, `open_set_objects(seed, "held_out")`), the held-out object's
view only, named prompts for it ("the {name}", "a {colour} {name}") and "the {name}" for
every other held-out category, which is absent. Last line: `select_acc_named=…
select_acc_paraphrase=… absent_accept=… select_acc_heldout=… absent_accept_heldout=…
heldout_prompts=…` (the trained figures as above; `heldout_prompts` counts the named ones).

    python benchmarks/perception.py --open-set-validation 40

measures instead the open-set rule for prompts that name an untrained category
(docs/experiments/2026-12-24-perception-open-set-rule.md) on the "validation" categories
in the first N validation scenes only, never a "held_out" one.
"""

from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np
import torch
from lensdff.perception.backend import VisionLanguageBackend, normalize
from lensdff.perception.config import DEFAULT_THRESHOLDS
from lensdff.perception.embedded import load_embedded_backend
from lensdff.perception.evaluation import (
    PROMPT_KINDS,
    TRAINING_SEED_MIN,
    SegmentSelection,
    evaluate_perception,
    held_out_prompt_set,
)
from lensdff.perception.features import crop_box, encode_boxes
from lensdff.perception.geometric import make_segmenter, validate_view
from lensdff.perception.select import CategoryCheck, library_category_check, score_candidates
from lensdff.perception.tunables import DEFAULT_CONFIG
from lensdff.shared.messages import Scene
from lensdff.shared.sim import (
    build_world,
    default_library,
    direct_client,
    make_scene,
    render_ground_truth_mask,
    render_observation,
    test_views,
)
from lensdff.shared.sim.objects.splits import (
    HELD_OUT_SCENE_SEEDS,
    VALIDATION_SCENE_SEEDS,
    open_set_objects,
)

PART_SEEDS = range(50001, 50021)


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
    parser.add_argument(
        "--open-set-validation",
        type=int,
        default=0,
        metavar="N",
        help="measure the open-set rule on the first N validation scenes instead",
    )
    parser.add_argument(
        "--heldout",
        type=int,
        default=0,
        metavar="N",
        help="also report the held-out categories on the first N held-out scenes",
    )
    args = parser.parse_args(argv)
    assert args.scenes < TRAINING_SEED_MIN
    torch.set_num_threads(args.threads)
    backend = load_embedded_backend()
    threshold = args.threshold
    if args.open_set_validation:
        seeds = VALIDATION_SCENE_SEEDS[: args.open_set_validation]
        open_set_validation(backend, library_category_check(backend), seeds, threshold)
        return 0
    check = None if args.no_category_check else library_category_check(backend)
    selection = SegmentSelection(threshold=threshold, category_check=check)
    trained = trained_figures(backend, args.scenes, selection)
    if args.heldout:
        heldout = held_out_figures(backend, HELD_OUT_SCENE_SEEDS[: args.heldout], selection)
        print(" ".join(f"{name}={value}" for name, value in {**trained, **heldout}.items()))
    return 0


def trained_figures(
    backend: VisionLanguageBackend, scenes: int, selection: SegmentSelection
) -> dict[str, str]:
    """The acceptance run on seeds 1..`scenes` (module docstring), printed; its named,
    paraphrase and absent figures, formatted as printed."""
    threshold, check = selection.threshold, selection.category_check
    evaluation = evaluate_perception(
        backend,
        range(1, scenes + 1),
        PART_SEEDS,
        selection=selection,
        prompts=held_out_prompt_set(PROMPT_KINDS, absent_names=backend.vocabulary.names()),
    )
    hits = {kind: [t.hit for t in evaluation.of(kind)] for kind in PROMPT_KINDS}
    not_found = {kind: evaluation.not_found(kind) for kind in PROMPT_KINDS}
    refused_by_check = {kind: evaluation.refused_by_check(kind) for kind in PROMPT_KINDS}
    # Speed: the first named prompt of each view ("the {name}"), found.
    timed = [
        t.timings_s for t in evaluation.of("named") if t.prompt.startswith("the ") and t.timings_s
    ]
    view_ms = [1000 * timings["total"] for timings in timed]
    stages: dict[str, list[float]] = {}
    for timings in timed:
        for stage, seconds in timings.items():
            stages.setdefault(stage, []).append(1000 * seconds)
    named = evaluation.rate("named")
    paraphrase = evaluation.rate("paraphrase")
    print(
        f"named-prompt selection:      {100 * named:.1f} % of {len(hits['named'])} prompts "
        f"({not_found['named']} not found at threshold {threshold})"
    )
    print(
        f"paraphrase selection:        {100 * paraphrase:.1f} % of {len(hits['paraphrase'])} "
        f"({not_found['paraphrase']} not found)"
    )
    absent = evaluation.rate("absent")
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
        f"part awareness:              {100 * evaluation.part_rate:.1f} % of "
        f"{evaluation.part_trials} objects {evaluation.part_by_category()}"
    )
    print(
        "median ms per stage: "
        + ", ".join(f"{stage} {statistics.median(v):.1f}" for stage, v in stages.items())
    )
    median_ms = statistics.median(view_ms) if view_ms else float("nan")
    print(f"absent_accepted={absent:.3f} absent_accepted_no_check={absent_no_check:.3f}")
    print(
        f"select_acc_named={named:.3f} select_acc_paraphrase={paraphrase:.3f} "
        f"part_acc={evaluation.part_rate:.3f} view_ms_median={median_ms:.1f}"
    )
    return {
        "select_acc_named": f"{named:.3f}",
        "select_acc_paraphrase": f"{paraphrase:.3f}",
        "absent_accept": f"{absent:.3f}",
    }


def held_out_figures(
    backend: VisionLanguageBackend, seeds: range, selection: SegmentSelection
) -> dict[str, str]:
    """Selection of the "held_out" categories and acceptance of absent ones in the held-out
    `seeds` (module docstring), printed with the selection per category; formatted as printed.
    Reported only: nothing is chosen on these figures (docs/perception.md)."""
    names = default_library().names(split="held_out")
    category = {seed: open_set_objects(seed, "held_out")[0] for seed in seeds}
    every = held_out_prompt_set(("named", "absent"), absent_names=names)

    def prompts(
        seed: int, scene: Scene, target: str, target_category: str, colour: str
    ) -> dict[str, list[str]]:
        """The held-out object's prompts; none for the train objects beside it."""
        if target_category != category[seed]:
            return {}
        return every(seed, scene, target, target_category, colour)

    evaluation = evaluate_perception(
        backend,
        seeds,
        selection=selection,
        prompts=prompts,
        scene_objects=lambda seed: open_set_objects(seed, "held_out"),
    )
    named, absent = evaluation.of("named"), evaluation.of("absent")
    selected = evaluation.rate("named")
    accepted = evaluation.rate("absent")
    print(f"held-out scenes {seeds.start}..{seeds.stop - 1}, categories {', '.join(names)}")
    print(
        f"held-out selection:          {100 * selected:.1f} % of {len(named)} prompts "
        f"({evaluation.not_found('named')} not found at threshold {selection.threshold})"
    )
    print(f"held-out absent accepted:    {100 * accepted:.1f} % of {len(absent)} prompts")
    print("held-out selection by category (hits/prompts, not found):")
    for name in names:
        trials = [t for t in named if category[t.seed] == name]
        hits = sum(t.hit for t in trials)
        missing = sum(t.not_found for t in trials)
        print(f"  {name}: {hits}/{len(trials)}, {missing} not found")
    return {
        "select_acc_heldout": f"{selected:.3f}",
        "absent_accept_heldout": f"{accepted:.3f}",
        "heldout_prompts": str(len(named)),
    }


def open_set_validation(
    backend: VisionLanguageBackend, check: CategoryCheck, seeds: range, threshold: float
) -> None:
    """Validation selection and absent acceptance of two rules for prompts naming a
    "validation" category (the check skips them): the score and threshold alone, and the
    best candidate no trained category claims more strongly than the prompt (its cosine
    with the prompt at least its cosine with every trained caption). One view per scene
    (the validation object's first wrist view); the winner is judged before merging."""
    names = default_library().names(split="validation")
    segmenter = make_segmenter("geometric")
    rules = ("similarity", "unclaimed")
    hits = dict.fromkeys(rules, 0)
    accepted = dict.fromkeys(rules, 0)
    present = absent = skipped = 0
    for seed in seeds:
        objects = open_set_objects(seed, "validation")
        scene = make_scene(seed, objects)
        target = next(o.name for o in scene.objects if o.category == objects[0])
        with direct_client() as client_id:
            build_world(scene, client_id)
            T_world_camera = test_views(scene, target)[0]
            observation = render_observation(client_id, T_world_camera)
            truth = render_ground_truth_mask(client_id, T_world_camera).mask(target)
        view = validate_view(
            observation.rgb, observation.depth_m, observation.K, observation.T_world_camera
        )
        candidates = segmenter.candidates(view, {})
        height, width = view.shape
        boxes = [crop_box(c.bbox_xyxy, height, width, DEFAULT_CONFIG) for c in candidates]
        dense = encode_boxes(backend, view.rgb, boxes)
        for name in names:
            prompt = normalize(backend.encode_text([f"the {name}"])[0])
            skipped += not check.applies_to(prompt)
            scores, pooled = score_candidates(candidates, dense, prompt, DEFAULT_CONFIG)
            claims = [float(np.max(check.captions @ p)) for p in pooled]
            above = [i for i, score in enumerate(scores) if score >= threshold]
            winners = {
                "similarity": max(above, key=scores.__getitem__, default=None),
                "unclaimed": max(
                    (i for i in above if scores[i] >= claims[i]),
                    key=scores.__getitem__,
                    default=None,
                ),
            }
            if name == objects[0]:
                present += 1
                for rule, winner in winners.items():
                    if winner is not None:
                        mask = candidates[winner].mask
                        hits[rule] += int((mask & truth).sum() / (mask | truth).sum() >= 0.5)
            else:
                absent += 1
                for rule, winner in winners.items():
                    accepted[rule] += int(winner is not None)
    print(f"validation scenes {seeds.start}..{seeds.stop - 1}, categories {', '.join(names)}")
    print(f"category check skipped for {skipped} of {present + absent} prompts")
    for rule in rules:
        print(
            f"{rule}: validation selection {hits[rule]}/{present} = "
            f"{hits[rule] / max(present, 1):.3f}; absent accepted {accepted[rule]}/{absent} = "
            f"{accepted[rule] / max(absent, 1):.3f}"
        )


if __name__ == "__main__":
    sys.exit(main())
