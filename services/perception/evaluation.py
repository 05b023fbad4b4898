"""Perception evaluation on held-out rendered scenes: how often a prompt selects its object.

One function, `evaluate_perception`, measures it for the benchmark
(`benchmarks/perception.py`), the training's held-out metrics
(`lensdff.perception.training`) and the tests:

- scenes: held-out 3-object scenes (`make_scene(seed, n_objects=3)`, seeds below
  `TRAINING_SEED_MIN`, so no scene was seen in training), each target's first wrist view
  (`test_views(scene, target)[0]`) rendered at 640x480, as the evaluator renders it;
- prompts per target (`held_out_prompt_set`): named ("the {name}", "a {colour} {name}"),
  paraphrase (`HELD_OUT_PARAPHRASES`, never training captions) and absent ("the {name}"
  for every "train" category of the library not in the scene, or every one of given
  names, such as the backend's trained vocabulary; the right answer is not found);
- selection, one of two:
  - `SegmentSelection`: the whole perception path (`segment`: the geometric segmenter,
    crop features, prompted selection with its threshold and category check); a hit is
    IoU >= 0.5 with the target's ground-truth mask, a `not_found` a miss; for absent
    prompts a hit is an accepted (wrong) object;
  - `GroundTruthSelection`: the backend alone: every object visible in the view is a
    candidate cut at its ground-truth box (padded like the segmenter's crop), the prompt
    picks the one whose mask-pooled feature is most similar;
- part awareness (`part_seeds`): one-object scenes of a mug and of a hammer, the first wrist
  view that shows both parts; a hit when the handle's pixels are on average more similar to
  "the handle of a mug/hammer" than the other part's.

The ground-truth masks (the simulator's labels) are used for scoring only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from lensdff.perception.backend import DenseFeatures, VisionLanguageBackend
from lensdff.perception.features import encode_boxes, mask_box, padded_box
from lensdff.perception.segment import segment
from lensdff.perception.select import CategoryCheck
from lensdff.perception.tunables import DEFAULT_CONFIG, SegmentConfig
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.messages import Scene
from lensdff.shared.sim import (
    SceneError,
    build_world,
    default_library,
    direct_client,
    make_scene,
    render_ground_truth_mask,
    render_observation,
    test_views,
)
from lensdff.shared.sim.objects.model import article
from tqdm import tqdm

# Scene seeds at or above this are training data; held-out metrics and benchmarks use seeds
# below it, so no benchmark scene was ever seen in training.
TRAINING_SEED_MIN = 100_000

# Prompts that never appear in training (nor do the aliases they share a word with): the
# paraphrase metric. {colour} is the target's colour word.
HELD_OUT_PARAPHRASES: dict[str, tuple[str, ...]] = {
    "mug": ("a coffee cup", "a cup for tea"),
    "soup can": ("a can of soup", "a tin of soup"),
    "mustard bottle": ("the {colour} bottle", "a bottle of mustard"),
    "water bottle": ("a bottle of water",),
    "hammer": ("a tool for hitting nails",),
    "screwdriver": ("a tool for turning screws",),
    "drill": ("a power tool",),
    "frying pan": ("a cooking pan",),
    "pitcher": ("a jug for water",),
    "bowl": ("a dish for soup",),
    "banana": ("a long curved fruit",),
    "teddy bear": ("a stuffed toy",),
    "cracker box": ("a box of biscuits",),
    "sugar box": ("a pack of sugar",),
}
PART_CHECK_CATEGORIES = {"mug": "body", "hammer": "head"}  # handle vs this part
PROMPT_KINDS = ("named", "paraphrase", "absent")
IOU_HIT = 0.5  # a segmented mask this close to the target's true mask is a hit
MIN_PART_PX = 30  # the part check's view shows at least this many pixels of both parts


def held_out_prompts(category: str, colour: str) -> list[str]:
    """The held-out paraphrases for an object of `category` painted `colour`."""
    return [p.format(colour=colour) for p in HELD_OUT_PARAPHRASES.get(category, ())]


# (seed, scene, target's name, target's category, target's colour word) -> kind -> prompts
PromptSet = Callable[[int, Scene, str, str, str], dict[str, list[str]]]


def held_out_prompt_set(
    kinds: Sequence[str] = PROMPT_KINDS, absent_names: Sequence[str] | None = None
) -> PromptSet:
    """The `kinds` of held-out prompts of a target (module docstring), in `PROMPT_KINDS`
    order; absent prompts name `absent_names` (default: the library's "train" categories)."""
    unknown = set(kinds) - set(PROMPT_KINDS)
    if unknown:
        raise ValueError(f"unknown prompt kinds {sorted(unknown)}; known: {PROMPT_KINDS}")

    def prompts(
        seed: int, scene: Scene, target: str, category: str, colour: str
    ) -> dict[str, list[str]]:
        in_scene = {item.category for item in scene.objects}
        names = default_library().names(split="train") if absent_names is None else absent_names
        every = {
            "named": [f"the {category}", f"{article(colour)} {colour} {category}"],
            "paraphrase": held_out_prompts(category, colour),
            "absent": [f"the {name}" for name in names if name not in in_scene],
        }
        return {kind: every[kind] for kind in PROMPT_KINDS if kind in kinds}

    return prompts


@dataclass(frozen=True)
class Trial:
    """One prompt in one view and what perception made of it.

    `hit`: the target selected (named, paraphrase) or, for an absent prompt, some object
    accepted. `chosen`: the selected object's name (ground-truth selection). `not_found`
    and `looks_like` (the category the check said the winner looks like, when it refused
    it): segment selection. `timings_s`, `n_points`, `feature_shape`: of the segmentation.
    """

    seed: int
    target: str
    kind: str
    prompt: str
    hit: bool
    chosen: str | None = None
    not_found: bool = False
    looks_like: str | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    n_points: int = 0
    feature_shape: tuple[int, ...] = ()


@dataclass(frozen=True)
class HeldOutView:
    """One rendered view of a scene's target: `rgb (H, W, 3) uint8`, `depth_m (H, W)`,
    `K (3, 3)`, `T_world_camera (4, 4)`, and every object's ground-truth `(H, W) bool` mask."""

    seed: int
    target: str
    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    masks: dict[str, np.ndarray]


class Selection(Protocol):
    """How a view's prompts are answered (`SegmentSelection`, `GroundTruthSelection`)."""

    def prepare(self, view: HeldOutView, backend: VisionLanguageBackend) -> Any | None:
        """Per-view state for `judge`, or None to skip the view."""
        ...

    def judge(
        self,
        state: Any,
        view: HeldOutView,
        kind: str,
        prompt: str,
        feature: np.ndarray,
        backend: VisionLanguageBackend,
    ) -> Trial: ...


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


@dataclass(frozen=True)
class SegmentSelection:
    """The whole perception path, `segment`, as the service runs it."""

    threshold: float
    category_check: CategoryCheck | None = None
    voxel_size_m: float | None = None
    config: SegmentConfig = DEFAULT_CONFIG
    min_target_px: int = 300  # a target with fewer true pixels is not really in view

    def prepare(self, view: HeldOutView, backend: VisionLanguageBackend) -> Any | None:
        return True if view.masks[view.target].sum() >= self.min_target_px else None

    def judge(
        self,
        state: Any,
        view: HeldOutView,
        kind: str,
        prompt: str,
        feature: np.ndarray,
        backend: VisionLanguageBackend,
    ) -> Trial:
        trial = Trial(view.seed, view.target, kind, prompt, hit=False)
        try:
            found = segment(
                view.rgb,
                view.depth_m,
                view.K,
                view.T_world_camera,
                feature,
                backend,
                config=self.config,
                threshold=self.threshold,
                category_check=self.category_check,
                voxel_size_m=self.voxel_size_m,
            )
        except NotFoundError as error:
            return _replace(trial, not_found=True, looks_like=error.details.get("looks_like"))
        hit = kind == "absent" or _iou(found.mask, view.masks[view.target]) >= IOU_HIT
        return _replace(
            trial,
            hit=hit,
            timings_s=dict(found.timings_s),
            n_points=len(found.points_world),
            feature_shape=tuple(found.features.shape),
        )


def _mask_pooled(features: DenseFeatures, mask: np.ndarray) -> np.ndarray:
    """The mask-pooled feature `(D,)`: mean of the pixels' features, renormalised."""
    v, u = np.nonzero(mask)
    pooled = features.sample(np.stack([u, v], axis=1)).mean(axis=0)
    return pooled / max(float(np.linalg.norm(pooled)), 1e-8)


@dataclass(frozen=True)
class GroundTruthSelection:
    """The backend alone, on the ground-truth masks of the objects visible in the view."""

    min_object_px: int = 60  # an object needs this many visible pixels to be a candidate
    padding_fraction: float = DEFAULT_CONFIG.crop_pad_fraction
    min_pad_px: int = DEFAULT_CONFIG.crop_pad_min_px

    def prepare(
        self, view: HeldOutView, backend: VisionLanguageBackend
    ) -> tuple[list[str], np.ndarray] | None:
        visible = [n for n, m in view.masks.items() if m.sum() >= self.min_object_px]
        if view.target not in visible or len(visible) < 2:
            return None  # a choice among one object is none
        height, width = view.rgb.shape[:2]
        boxes = [
            padded_box(
                mask_box(view.masks[n]), height, width, self.padding_fraction, self.min_pad_px
            )
            for n in visible
        ]
        features = encode_boxes(backend, view.rgb, boxes)
        pooled = np.stack(
            [_mask_pooled(f, view.masks[n]) for f, n in zip(features, visible, strict=True)]
        )  # (candidates, D)
        return visible, pooled

    def judge(
        self,
        state: Any,
        view: HeldOutView,
        kind: str,
        prompt: str,
        feature: np.ndarray,
        backend: VisionLanguageBackend,
    ) -> Trial:
        visible, pooled = state
        chosen = visible[int(np.argmax(pooled @ feature))]
        hit = kind == "absent" or chosen == view.target
        return Trial(view.seed, view.target, kind, prompt, hit=hit, chosen=chosen)


def _replace(trial: Trial, **changes: Any) -> Trial:
    return Trial(**{**trial.__dict__, **changes})


@dataclass(frozen=True)
class PerceptionEvaluation:
    """Every trial of an evaluation, and the part check's hits and trials per category."""

    trials: list[Trial]
    parts: dict[str, dict[str, int]]

    def of(self, kind: str) -> list[Trial]:
        return [t for t in self.trials if t.kind == kind]

    def rate(self, kind: str) -> float:
        """The fraction of `kind`'s trials that hit (0 without trials)."""
        trials = self.of(kind)
        return sum(t.hit for t in trials) / len(trials) if trials else 0.0

    def not_found(self, kind: str) -> int:
        return sum(t.not_found for t in self.of(kind))

    def refused_by_check(self, kind: str) -> int:
        return sum(t.looks_like is not None for t in self.of(kind))

    @property
    def part_trials(self) -> int:
        return sum(p["total"] for p in self.parts.values())

    @property
    def part_rate(self) -> float:
        return round(sum(p["hits"] for p in self.parts.values()) / max(self.part_trials, 1), 4)

    def part_by_category(self) -> dict[str, float]:
        return {k: round(v["hits"] / max(v["total"], 1), 4) for k, v in self.parts.items()}

    def metrics(self) -> dict[str, Any]:
        """The held-out metrics the training records in its weights file."""
        failures = [
            f"seed {t.seed}: {t.prompt!r} -> {t.chosen}"
            for t in self.trials
            if not t.hit and t.kind != "absent"
        ]
        return {
            "named_selection": round(self.rate("named"), 4),
            "named_trials": len(self.of("named")),
            "paraphrase_selection": round(self.rate("paraphrase"), 4),
            "paraphrase_trials": len(self.of("paraphrase")),
            "part_handle": self.part_rate,
            "part_trials": self.part_trials,
            "part_by_category": self.part_by_category(),
            "failures": failures[:30],
        }


def evaluate_perception(
    backend: VisionLanguageBackend,
    scene_seeds: Sequence[int],
    part_seeds: Sequence[int] = (),
    *,
    selection: Selection | None = None,
    prompts: PromptSet | None = None,
    scene_objects: Callable[[int], Sequence[str]] | None = None,
    part_padding_fraction: float = DEFAULT_CONFIG.crop_pad_fraction,
    part_min_pad_px: int = DEFAULT_CONFIG.crop_pad_min_px,
    show_progress: bool = True,
) -> PerceptionEvaluation:
    """Selection trials over the held-out `scene_seeds` and the part check over `part_seeds`
    (module docstring). `selection` defaults to `GroundTruthSelection()`, `prompts` to
    named and paraphrase prompts (`held_out_prompt_set`); `scene_objects(seed)` names a
    scene's objects (such as `open_set_objects(seed, "held_out")`), by default three "train"
    categories drawn by the seed. Seeds must be held out."""
    if any(s >= TRAINING_SEED_MIN for s in list(scene_seeds) + list(part_seeds)):
        raise BadRequestError(f"held-out seeds must be below {TRAINING_SEED_MIN}")
    selection = selection or GroundTruthSelection()
    prompts = prompts or held_out_prompt_set(("named", "paraphrase"))
    trials: list[Trial] = []
    for view, scene in _held_out_views(scene_seeds, show_progress, scene_objects):
        state = selection.prepare(view, backend)
        if state is None:
            continue
        target = next(o for o in scene.objects if o.name == view.target)
        colour = default_library().build(target.category, target.seed).colour_word
        for kind, texts in prompts(view.seed, scene, target.name, target.category, colour).items():
            if not texts:
                continue
            for text, feature in zip(texts, backend.encode_text(texts), strict=True):
                trials.append(selection.judge(state, view, kind, text, feature, backend))
    parts = part_awareness(
        backend, part_seeds, part_padding_fraction, part_min_pad_px, show_progress
    )
    return PerceptionEvaluation(trials=trials, parts=parts)


def _held_out_views(
    scene_seeds: Sequence[int],
    show_progress: bool,
    scene_objects: Callable[[int], Sequence[str]] | None = None,
) -> Iterator[tuple[HeldOutView, Scene]]:
    """Each target's first wrist view of each 3-object scene (scenes that do not fit on
    the table are skipped)."""
    for seed in tqdm(scene_seeds, desc="held-out scenes", disable=not show_progress):
        objects = None if scene_objects is None else list(scene_objects(int(seed)))
        try:
            scene = make_scene(int(seed), objects, n_objects=3)
        except SceneError:  # three objects that do not fit on the table
            continue
        with direct_client() as client_id:
            build_world(scene, client_id)
            for target in scene.objects:
                T_world_camera = test_views(scene, target.name)[0]
                observation = render_observation(client_id, T_world_camera)
                truth = render_ground_truth_mask(client_id, T_world_camera)
                yield (
                    HeldOutView(
                        seed=int(seed),
                        target=target.name,
                        rgb=observation.rgb,
                        depth_m=observation.depth_m,
                        K=observation.K,
                        T_world_camera=observation.T_world_camera,
                        masks={o.name: truth.mask(o.name) for o in scene.objects},
                    ),
                    scene,
                )


def _mean_similarity(features: DenseFeatures, mask: np.ndarray, text: np.ndarray) -> float:
    """Mean over the mask's pixels of their feature's cosine with `text: (D,)`."""
    v, u = np.nonzero(mask)
    return float((features.sample(np.stack([u, v], axis=1)) @ text).mean())


def part_awareness(
    backend: VisionLanguageBackend,
    part_seeds: Sequence[int],
    padding_fraction: float = DEFAULT_CONFIG.crop_pad_fraction,
    min_pad_px: int = DEFAULT_CONFIG.crop_pad_min_px,
    show_progress: bool = True,
) -> dict[str, dict[str, int]]:
    """category -> {"hits", "total"} of the handle-vs-other-part check (module docstring)."""
    parts: dict[str, dict[str, int]] = {}
    for category, other in PART_CHECK_CATEGORIES.items():
        parts[category] = {"hits": 0, "total": 0}
        text = backend.encode_text([f"the handle of {article(category)} {category}"])[0]
        for seed in tqdm(part_seeds, desc=f"held-out {category}s", disable=not show_progress):
            scene = make_scene(int(seed), [category])
            with direct_client() as client_id:
                build_world(scene, client_id)
                for T_world_camera in test_views(scene, category):
                    truth = render_ground_truth_mask(client_id, T_world_camera)
                    handle, rest = truth.mask(category, "handle"), truth.mask(category, other)
                    if handle.sum() >= MIN_PART_PX and rest.sum() >= MIN_PART_PX:
                        break
                else:
                    continue
                rgb = render_observation(client_id, T_world_camera).rgb
                height, width = rgb.shape[:2]
                box = padded_box(
                    mask_box(truth.mask(category)), height, width, padding_fraction, min_pad_px
                )
                crop_features = backend.encode_crop(rgb, box)
                hit = _mean_similarity(crop_features, handle, text) > _mean_similarity(
                    crop_features, rest, text
                )
                parts[category]["hits"] += int(hit)
                parts[category]["total"] += 1
    return parts
