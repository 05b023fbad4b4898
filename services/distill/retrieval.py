"""Demo retrieval (paper Sec. III-B, F3RM's strategy; docs/method.md): which stored demo a
`field` request aligns with when it names none, as pure functions on summaries and arrays.

- `retrievable_demos`: the demos a request may use: of its primitive (the caller lists
  them) and its vision-language backend, not of an excluded object; NotFoundError, saying
  why, when there are none.
- `retrieve`: rank candidates by the cosine of their grasp feature with the test prompt's
  language feature (the paper's rule), or, with validation tallies (rule "validated"),
  by their estimated validation success first.
- `choose_demo`: both, with the request's rule.
- `check_demo`: a demo the request named must be of its backend and primitive.
- `demo_grasp_feature`: what a demo is retrieved by, its grasp's mean raw feature.
- `single_view`: the points of a fused demo cloud from one of its recorded views
  (`demo_view`, an ablation).

Shapes: grasp features and language features (D,) float32.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from lensdff.distill.domain import cosine, language_vector
from lensdff.distill.views import Cloud
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.grasping.features import FeatureField, mean_grasp_feature
from lensdff.shared.messages import DemoSummary, RetrievalRule


@dataclass(frozen=True)
class RetrievalScore:
    demo_id: str
    score: float  # cosine(grasp feature, test prompt language feature), in [-1, 1]
    validated: float | None = None  # estimated validation success ("validated" rule)


@dataclass(frozen=True)
class Retrieval:
    """`best` is the chosen demo id; `ranking` lists every candidate, best first."""

    best: str
    ranking: tuple[RetrievalScore, ...]

    def scores(self) -> dict[str, float]:
        """demo_id -> cosine of its grasp feature with the test prompt, every candidate."""
        return {r.demo_id: r.score for r in self.ranking}

    def validated(self) -> dict[str, float]:
        """demo_id -> estimated validation success, of the candidates that have one."""
        return {r.demo_id: r.validated for r in self.ranking if r.validated is not None}


def retrieve(
    candidates: Sequence[tuple[str, np.ndarray]],
    test_language: np.ndarray,
    validation: Mapping[str, tuple[int, int]] | None = None,
    prior_grasps: float = 10.0,
) -> Retrieval:
    """Pick a demo for the test prompt among one primitive's demos.

    candidates: (demo_id, grasp_feature (D,)) for the demos of the requested primitive;
    test_language: (D,). Without `validation` (or when no candidate has a tally in it) this
    is the paper's rule: the demo whose grasp feature is most cosine-similar to the test
    prompt. validation: demo_id -> (held, grasps) from grasps planned with that demo on
    validation objects (`lensdff tune demos`); then candidates rank by their estimated
    success first, the cosine second. The estimate shrinks each tally towards the
    candidates' pooled rate by `prior_grasps` grasps, (held + prior * pooled) / (grasps +
    prior), so a demo with few or no validation grasps sits near the average rather than
    at an extreme. Ties keep the candidates' order. NotFoundError when empty.
    """
    if len(candidates) == 0:
        raise NotFoundError("no demo of this primitive to retrieve; add one first")
    test_language = language_vector(test_language, "test language feature")
    if not (math.isfinite(prior_grasps) and prior_grasps > 0):
        raise BadRequestError(f"prior_grasps must be positive, got {prior_grasps}")
    tallies = {
        demo_id: validation[demo_id]
        for demo_id, _ in candidates
        if validation is not None and demo_id in validation
    }
    pooled = None
    if tallies:
        pooled = sum(h for h, _ in tallies.values()) / sum(n for _, n in tallies.values())
    scores = []
    for demo_id, grasp_feature in candidates:
        vector = language_vector(
            grasp_feature, f"grasp feature of demo {demo_id!r}", test_language.size
        )
        validated = None
        if pooled is not None:
            held, grasps = tallies.get(demo_id, (0, 0))
            validated = (held + prior_grasps * pooled) / (grasps + prior_grasps)
        scores.append(
            RetrievalScore(
                demo_id=demo_id, score=cosine(vector, test_language), validated=validated
            )
        )
    ranking = tuple(sorted(scores, key=lambda item: (-(item.validated or 0.0), -item.score)))
    return Retrieval(best=ranking[0].demo_id, ranking=ranking)


def retrievable_demos(
    demos: Sequence[DemoSummary], primitive: str, backend: str, exclude_objects: Collection[str]
) -> set[str]:
    """Ids of `demos` (the store's demos of `primitive`) recorded with `backend` and not of
    an object in `exclude_objects`. NotFoundError when there are none: it names the other
    backends the store has demos of (their features live in another space)."""
    usable = {
        d.demo_id for d in demos if d.backend == backend and d.object_name not in exclude_objects
    }
    if not usable:
        others = sorted({d.backend for d in demos} - {backend})
        raise NotFoundError(
            f"no {primitive} demo recorded with vision-language backend {backend!r}"
            + (
                f" (the store has {primitive} demos of {', '.join(others)}: "
                "their features live in another space; record the demos again)"
                if others
                else "; add or record one first"
            ),
            details={"primitive": primitive, "backend": backend},
        )
    return usable


def choose_demo(
    demos: Sequence[DemoSummary],
    candidates: Sequence[tuple[str, np.ndarray]],
    test_language: np.ndarray,
    *,
    primitive: str,
    backend: str,
    exclude_objects: Collection[str],
    rule: RetrievalRule,
    validation: Mapping[str, tuple[int, int]],
    prior_grasps: float,
) -> Retrieval:
    """The demo for a request that names none, with every candidate's scores.

    demos: the store's demos of `primitive`; candidates: (demo_id, grasp_feature (D,)) of
    those the store's backend can use; test_language: (D,). rule "validated" ranks by the
    `validation` tallies (demo_id -> (held, grasps)), "language" ignores them.
    """
    usable = retrievable_demos(demos, primitive, backend, exclude_objects)
    return retrieve(
        [c for c in candidates if c[0] in usable],
        test_language,
        validation if rule == "validated" else None,
        prior_grasps,
    )


def check_demo(demo: DemoSummary, backend: str, primitive: str) -> None:
    """BadRequestError unless `demo` was recorded with `backend` and is a `primitive` demo."""
    if demo.backend != backend:
        raise BadRequestError(
            f"demo {demo.demo_id!r} was recorded with vision-language backend "
            f"{demo.backend!r} but the test features come from {backend!r}: "
            "their feature spaces differ"
        )
    if demo.primitive != primitive:
        raise BadRequestError(f"demo {demo.demo_id!r} is a {demo.primitive} demo, not {primitive}")


def demo_grasp_feature(
    demo: Cloud, T_world_palm: np.ndarray, joints_target_rad: np.ndarray
) -> np.ndarray:
    """The mean raw feature (D,) float32 of the fused demo cloud at its grasp's hand points
    (T_world_palm (4, 4) world, joints (15,) rad): what `retrieve` compares with a test
    prompt's language feature."""
    field = FeatureField(points=demo.points_world, features=np.asarray(demo.features, np.float32))
    return np.asarray(mean_grasp_feature(field, T_world_palm, joints_target_rad), np.float32)


def single_view(cloud: Cloud, view: int, demo_id: str) -> Cloud:
    """The points of a fused demo cloud that came from its `view`-th recorded view, in
    camera order (ablation). A view where perception did not find the object was not
    recorded, so 0 is the first view that saw it."""
    if cloud.view_index is None:
        raise BadRequestError(f"demo {demo_id!r} does not record which view each point came from")
    recorded = sorted(set(np.asarray(cloud.view_index).tolist()))
    if view >= len(recorded):
        raise BadRequestError(
            f"demo_view {view} is out of range: demo {demo_id!r} has {len(recorded)} recorded "
            f"views (cameras {recorded}); demo_view counts them from 0"
        )
    keep = np.asarray(cloud.view_index) == recorded[view]
    return Cloud(
        points_world=cloud.points_world[keep],
        normals_world=cloud.normals_world[keep],
        colors_rgb=cloud.colors_rgb[keep],
        features=cloud.features[keep],
        view_index=np.asarray(cloud.view_index)[keep],
    )
