"""Prompted selection: which candidate of a view the prompt names (docs/method.md, the selection).

The candidates come from a class-agnostic segmenter (`lensdff.perception.geometric`). Each
is scored by the cosine between the prompt's text feature and its mask-pooled,
unit-normalised crop features (`score_candidates`). The winner (`choose_winner`) is the best
score or, with the category check (`CategoryCheck`), the best score among the candidates
that look like the category the prompt names. The check knows only the categories the
vision model was trained on (`lensdff.perception.vocabulary`): a prompt that names another
one (an untrained library category, a user catalogue object) is selected by its score
alone. Below the threshold, or failing the check, the view has no such object
(`check_found` raises `NotFoundError`, carrying the best score, so the caller takes the
next view). Pieces of the winner's object that clustering split apart join it
(`merge_parts`): by their score (an occlusion split), unless the prompt names a part
(`names_a_part`), or by nearness in 3D (a thin junction).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
from lensdff.perception.backend import DenseFeatures, VisionLanguageBackend, normalize
from lensdff.perception.config import (
    CATEGORY_MIN_AGREEMENT,
    CATEGORY_TEXT_TEMPERATURE,
    CATEGORY_VISION_TEMPERATURE,
)
from lensdff.perception.geometric import Candidate, masks_touch, points_near
from lensdff.perception.tunables import DEFAULT_CONFIG, SegmentConfig
from lensdff.perception.vocabulary import Vocabulary, known_vocabulary
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.sim.objects import default_library
from lensdff.shared.sim.objects.library import ObjectLibrary


def _softmax(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max())
    return shifted / shifted.sum()


@dataclass(frozen=True)
class CategoryCheck:
    """The winner must look like what the prompt names, not like another known category.

    A cosine threshold alone lets a prompt for an absent object pick whatever the view
    holds (the best cluster always resembles some prompt a little). With a closed
    vocabulary (the category names the vision model was trained on), both sides become a
    distribution over categories: the prompt's `softmax(captions @ prompt /
    text_temperature)` and the winner's `softmax(captions @ pooled / vision_temperature)`;
    their inner product, the chance that both name the same category, must reach
    `min_agreement`. Paraphrases pass because the text model maps them near their
    category's caption.
    Chosen by measurement: docs/experiments/2026-12-13-perception-threshold-and-category-check.md.

    The check applies to a prompt that names a trained category (`applies_to`): its
    nearest naming caption (`naming_captions`: "a {x}" for every name and alias of the
    trained categories, then of the library's other categories) is a trained category's
    (`naming_trained`). Without naming captions (every known category is trained) it
    applies to every prompt.
    """

    names: tuple[str, ...]  # (R,) trained category names
    captions: np.ndarray  # (R, D) unit text features of "a {name}"
    text_temperature: float
    vision_temperature: float
    min_agreement: float
    naming_captions: np.ndarray | None = None  # (K, D) unit text features of "a {x}"
    naming_trained: tuple[bool, ...] = ()  # (K,) whether x names a trained category

    def __post_init__(self) -> None:
        if self.captions.ndim != 2 or len(self.captions) != len(self.names) or not self.names:
            raise ValueError(
                f"captions must be (R, D) with one row per name: {self.captions.shape} "
                f"for {len(self.names)} names"
            )
        if self.naming_captions is not None and (
            self.naming_captions.ndim != 2 or len(self.naming_captions) != len(self.naming_trained)
        ):
            raise ValueError(
                f"naming_captions must be (K, D) with one flag per row: "
                f"{self.naming_captions.shape} for {len(self.naming_trained)} flags"
            )

    def applies_to(self, prompt: np.ndarray) -> bool:
        """Whether `prompt (D,)` names a trained category (its nearest naming caption)."""
        if self.naming_captions is None or all(self.naming_trained):
            return True
        return self.naming_trained[int(np.argmax(self.naming_captions @ prompt))]

    def judge(self, prompt: np.ndarray, pooled: np.ndarray) -> tuple[float, str]:
        """(agreement, the category `pooled (D,)` looks most like) for `prompt (D,)`."""
        looks = self.captions @ pooled  # (R,)
        agreement = float(
            _softmax(self.captions @ prompt / self.text_temperature)
            @ _softmax(looks / self.vision_temperature)
        )
        return agreement, self.names[int(np.argmax(looks))]

    def named_by(self, prompt: np.ndarray) -> str:
        """The category `prompt (D,)` names most likely (its nearest caption)."""
        return self.names[int(np.argmax(self.captions @ prompt))]


def library_category_check(
    backend: VisionLanguageBackend, library: ObjectLibrary | None = None
) -> CategoryCheck:
    """The category check over the categories `backend` was trained on (its vocabulary;
    for an open-vocabulary backend, every category of `library`), with the measured
    defaults. `library` (default: `default_library()`, user catalogues in
    `LENSDFF_OBJECT_CATALOGUES` included) supplies the names a prompt may name: one that
    names a library category outside the vocabulary is not checked."""
    library = default_library() if library is None else library
    vocabulary = known_vocabulary(backend, library)
    names = vocabulary.names()
    untrained = [c for c in library if not vocabulary.knows(c.name)]
    naming_captions = None
    naming_trained: tuple[bool, ...] = ()
    if untrained:
        trained_texts = _naming_texts(vocabulary, library)
        untrained_texts = [text for c in untrained for text in (c.name, *c.aliases)]
        naming_captions = normalize(
            backend.encode_text([f"a {text}" for text in trained_texts + untrained_texts])
        )
        naming_trained = (True,) * len(trained_texts) + (False,) * len(untrained_texts)
    return CategoryCheck(
        names=names,
        captions=normalize(backend.encode_text([f"a {name}" for name in names])),
        text_temperature=CATEGORY_TEXT_TEMPERATURE,
        vision_temperature=CATEGORY_VISION_TEMPERATURE,
        min_agreement=CATEGORY_MIN_AGREEMENT,
        naming_captions=naming_captions,
        naming_trained=naming_trained,
    )


def _naming_texts(vocabulary: Vocabulary, library: ObjectLibrary) -> list[str]:
    """Every name of the trained categories: theirs, their trained aliases, and the
    library's aliases of them (a held-out alias still names its category)."""
    texts: list[str] = []
    for category in vocabulary.categories:
        texts += [category.name, *category.aliases]
        if category.name in library:
            texts += list(library.category(category.name).aliases)
    return list(dict.fromkeys(texts))


# ---- part prompts ----------------------------------------------------------------------------
def library_part_names(library: ObjectLibrary | None = None) -> frozenset[str]:
    """The named parts of `library`'s objects (default: `default_library()`, user
    catalogues in `LENSDFF_OBJECT_CATALOGUES` included) that have more than one
    ("handle", "ear cups")."""
    library = default_library() if library is None else library
    return Vocabulary.of_library(library).part_names()


def known_part_names(
    backend: VisionLanguageBackend, library: ObjectLibrary | None = None
) -> frozenset[str]:
    """The part names a part prompt may name for `backend`: those of its trained
    vocabulary; for an open-vocabulary backend, those of `library` (`library_part_names`)."""
    library = default_library() if library is None else library
    return known_vocabulary(backend, library).part_names()


@cache
def _part_of_pattern(part_names: frozenset[str]) -> re.Pattern[str]:
    """One pattern for "<any of part_names> of", built once per set of names."""
    alternatives = "|".join(re.escape(part) for part in sorted(part_names, key=len, reverse=True))
    return re.compile(rf"\b(?:{alternatives}) of\b")


def names_a_part(prompt: str, part_names: frozenset[str]) -> bool:
    """Whether `prompt` names a part of an object ("the handle of the drill"): one of
    `part_names` followed by "of". "A bottle of mustard" names an object."""
    if not part_names:
        return False
    text = " ".join(prompt.lower().split())
    return _part_of_pattern(part_names).search(text) is not None


# ---- scoring ---------------------------------------------------------------------------------
def validate_prompt_feature(prompt_feature: np.ndarray, feature_dim: int) -> np.ndarray:
    """The prompt's text feature as a unit (D,) float32; `BadRequestError` if unusable."""
    feature = np.asarray(prompt_feature, dtype=np.float32)
    if feature.ndim != 1 or feature.size == 0:
        raise BadRequestError(
            f"prompt_feature must be a non-empty (D,) vector, got {feature.shape}"
        )
    if feature.size != feature_dim:
        raise BadRequestError(
            f"prompt_feature has {feature.size} dims but the backend's features have {feature_dim}"
        )
    if not np.isfinite(feature).all() or float(np.linalg.norm(feature)) < 1e-8:
        raise BadRequestError("prompt_feature must be finite and non-zero")
    return normalize(feature)


def score_candidates(
    candidates: list[Candidate],
    dense_crops: list[DenseFeatures],
    prompt: np.ndarray,
    config: SegmentConfig = DEFAULT_CONFIG,
) -> tuple[list[float], list[np.ndarray]]:
    """(cosine of each candidate with `prompt (D,)` unit, its `(D,)` unit pooled feature):
    the mean of its crop's features at (an even subsample of at most `score_max_pixels` of)
    its pixels, unit-normalised."""
    scores: list[float] = []
    pooled: list[np.ndarray] = []
    for candidate, dense in zip(candidates, dense_crops, strict=True):
        # An even subsample scores as well as all pixels; only the winner needs them all.
        step = max(1, -(-len(candidate.uv) // config.score_max_pixels))
        features = dense.sample(candidate.uv[::step])  # (<= score_max_pixels, D)
        pooled.append(normalize(features.mean(axis=0)))
        scores.append(float(pooled[-1] @ prompt))
    return scores, pooled


def judge_candidates(
    category_check: CategoryCheck | None, prompt: np.ndarray, pooled: list[np.ndarray]
) -> list[tuple[float, str]]:
    """(agreement, the category it looks like) of each candidate; none without a check."""
    return [category_check.judge(prompt, p) for p in pooled] if category_check else []


def choose_winner(
    scores: list[float],
    agreements: list[float],
    threshold: float,
    config: SegmentConfig,
    category_check: CategoryCheck | None,
) -> int:
    """The candidate that wins the prompt: the best score, or, with the category check
    and `select_agreement_ratio`, the best score among the candidates above `threshold`
    whose category agreement is at least that fraction of the best such agreement (an
    object that merely scores a little better but looks like another category loses).
    """
    best = int(np.argmax(scores))
    if category_check is None or config.select_agreement_ratio <= 0:
        return best
    above = [i for i, score in enumerate(scores) if score >= threshold]
    most = max((agreements[i] for i in above), default=0.0)
    if most < category_check.min_agreement:
        return best  # refused by the check below, as by the score alone
    floor = config.select_agreement_ratio * most
    return max((i for i in above if agreements[i] >= floor), key=scores.__getitem__)


def check_found(
    scores: list[float],
    judged: list[tuple[float, str]],
    best: int,
    threshold: float,
    category_check: CategoryCheck | None,
) -> None:
    """`NotFoundError` (details "best_score", "scores", "threshold"; "looks_like",
    "category_agreement") when the winner `best` is below `threshold` or, with the
    category check, looks like another category than the prompt names."""
    if scores[best] < threshold:
        raise NotFoundError(
            f"no object in the view matches the prompt: best score {scores[best]:.3f} is "
            f"below the threshold {threshold:.3f}; try another view",
            details={"best_score": scores[best], "scores": scores, "threshold": threshold},
        )
    if category_check is None:
        return
    agreement, looks_like = judged[best]
    if agreement < category_check.min_agreement:
        raise NotFoundError(
            f"no object in the view matches the prompt: the best candidate (score "
            f"{scores[best]:.3f}) looks like a {looks_like}, and its category agrees with "
            f"the prompt's only {agreement:.3f} (below {category_check.min_agreement:g}); "
            "try another view",
            details={
                "best_score": scores[best],
                "scores": scores,
                "threshold": threshold,
                "looks_like": looks_like,
                "category_agreement": agreement,
            },
        )


# ---- merge rules -----------------------------------------------------------------------------
def _nothing(_: int) -> bool:
    """No candidate may join by its score."""
    return False


def merge_eligibility(
    judged: list[tuple[float, str]],
    prompt: np.ndarray,
    category_check: CategoryCheck | None,
    config: SegmentConfig,
    part_prompt: bool,
) -> Callable[[int], bool] | None:
    """Which candidates may join the winner by their score; None: any.

    A part prompt ("the handle of the drill"): none, so the cloud is the part. With the
    category check, a neighbour joins by its score only if it too looks like what the prompt
    names: a soup can standing against a sugar box scores well enough to merge the box. With
    `merge_same_category`, it must look most like that very category, not merely agree a
    little (docs/benchmark.md, "Neighbours merged in, and the winner's category").
    """
    if part_prompt:
        return _nothing
    if category_check is None:
        return None
    named = category_check.named_by(prompt)
    return [
        a >= category_check.min_agreement and (looks == named or not config.merge_same_category)
        for a, looks in judged
    ].__getitem__


def merge_parts(
    candidates: list[Candidate],
    scores: list[float],
    best: int,
    threshold: float,
    config: SegmentConfig,
    eligible: Callable[[int], bool] | None = None,
) -> list[int]:
    """The winner and the candidates that join it, grown transitively. A candidate joins
    when its mask touches a member's in the image (within `merge_gap_px`) and either

    - it scores at least `merge_score_ratio` of the winner (and is `eligible`, when given)
      and touches the winner or another member that joined by its score: occlusion splits
      one object at a depth jump, so the pieces are far apart in 3D but adjacent in the
      image, and each must look like the prompt; or
    - it comes within `join_gap_m` of a member in 3D, whatever it scores (the junction
      join): a thin junction splits one object into pieces near in 3D too, of which one may
      look nothing like the prompt (a screwdriver's handle without its shaft).

    A piece joined by nearness does not extend the reach of the score rule, so a
    neighbour that only touches it (another object that happens to score well) stays out.
    """
    floor = config.merge_score_ratio * scores[best]
    matching = {
        i
        for i in range(len(candidates))
        if i != best and scores[i] >= floor and (eligible is None or eligible(i))
    }
    joins_near = config.join_gap_m > 0
    pending = [i for i in range(len(candidates)) if i != best and (joins_near or i in matching)]
    members = [best]
    scored_members = [best]  # the winner and those that joined by their score
    structure = np.ones((2 * config.merge_gap_px + 1,) * 2, dtype=bool)

    # Pure in (i, j) and asked again on every pass of the growth loop: computed once.
    @cache
    def touches(i: int, j: int) -> bool:
        return masks_touch(candidates[i], candidates[j], config.merge_gap_px, structure)

    @cache
    def near(i: int, j: int) -> bool:
        return points_near(candidates[i], candidates[j], config.join_gap_m)

    grown = True
    while grown and pending:
        grown = False
        for i in list(pending):
            scored = i in matching and any(touches(i, j) for j in scored_members)
            if not scored and not (
                joins_near
                and any(touches(i, j) for j in members)
                and any(near(i, j) for j in members)
            ):
                continue
            members.append(i)
            if scored:
                scored_members.append(i)
            pending.remove(i)
            grown = True
    return members


def union(candidates: list[Candidate], members: list[int]) -> Candidate:
    """One candidate of the `members` of `candidates`: masks or'ed, pixels and points joined."""
    mask = np.zeros_like(candidates[members[0]].mask)
    for i in members:
        mask |= candidates[i].mask
    ys, xs = np.nonzero(mask)
    return Candidate(
        mask=mask,
        bbox_xyxy=(int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1),
        uv=np.concatenate([candidates[i].uv for i in members]),
        points_world=np.concatenate([candidates[i].points_world for i in members]),
    )
