"""The simulation benchmark over the live services (paper, Sec. IV-A protocol).

For every test scene: render the test views, ask the planner's `grasp` endpoint for each
target (single view with fallback), run the returned grasps in the evaluator and count how
many were held longer than 0/1/2/3 s. The same scenes and seeds for every method:

- `sampler`: the normal-based initialisation alone (`sampler_only`),
- `none`: optimisation on raw vision features, no alignment,
- `enhance`: + language feature enhancement (Eq. 1),
- `lensdff`: + test-time language alignment (Eq. 2-3).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lensdff.app.plan import TEST_SCENES, TestScene, TestTarget
from lensdff.app.record import scene_of
from lensdff.shared.client import Client
from lensdff.shared.errors import LensdffError
from lensdff.shared.messages import (
    EvaluateReply,
    EvaluateRequest,
    GraspReply,
    GraspRequest,
    ObserveReply,
    ObserveRequest,
    Scene,
)

METHODS: tuple[str, ...] = ("sampler", "none", "enhance", "lensdff")
# Beyond the alignment ablations: multi-view test clouds (every test view that shows the
# target, fused), single-view demos (the points of the demo's first view only), the
# planner without its collision penalty (which is on by default: it keeps the hand above
# the table plane and off the other objects the view shows) and the paper's demo retrieval
# (grasp feature against the test prompt) instead of distill's validated one.
ABLATIONS: tuple[str, ...] = (
    "lensdff_multiview",
    "lensdff_single_view_demo",
    "lensdff_no_collision",
    "lensdff_language_retrieval",
)
ALL_METHODS: tuple[str, ...] = METHODS + ABLATIONS
BUCKETS: tuple[str, ...] = ("3", "2", "1", "0")


@dataclass
class TargetOutcome:
    method: str
    layout: int
    scene_seed: int
    target: str
    primitive: str
    prompt: str
    held_s: list[float] = field(default_factory=list)  # one per evaluated grasp
    held_over: dict[str, int] = field(default_factory=dict)  # bucket -> grasps held longer
    # One per evaluated grasp: the pre-grasp hand inside the table or another object
    # (the evaluator's `pregrasp_penetration`; the paper's protocol does not check it).
    penetrating: list[bool] = field(default_factory=list)
    # Grasps held > 3 s whose pre-grasp hand was clear of the table and the other objects:
    # the ones a robot could execute as planned.
    held_clear: int = 0
    view_index: int | None = None
    demo_id: str | None = None
    similarity: float | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    best_grasp: dict | None = None  # the lowest-energy grasp (Grasp fields, JSON-able)


@dataclass
class BenchmarkResult:
    outcomes: list[TargetOutcome]
    layouts: list[int]
    num_grasps: int
    wall_s: float
    scenes: dict[int, Scene] = field(default_factory=dict)  # by seed (for pictures)

    def grasps(self, method: str) -> int:
        return sum(len(o.held_s) if o.error is None else 0 for o in self._of(method)) + sum(
            self.num_grasps for o in self._of(method) if o.error is not None
        )

    def _of(self, method: str) -> list[TargetOutcome]:
        return [o for o in self.outcomes if o.method == method]

    def fraction(self, method: str, bucket: str) -> float:
        """Held > bucket seconds over all grasps asked for (a failed request counts 0)."""
        total = len(self._of(method)) * self.num_grasps
        held = sum(o.held_over.get(bucket, 0) for o in self._of(method))
        return held / total if total else 0.0

    def fraction_clear(self, method: str) -> float:
        """Held > 3 s with the pre-grasp hand clear of the table and the other objects,
        over all grasps asked for."""
        total = len(self._of(method)) * self.num_grasps
        return sum(o.held_clear for o in self._of(method)) / total if total else 0.0

    def fraction_penetrating(self, method: str) -> float:
        """Evaluated grasps whose pre-grasp hand was inside the table or another object."""
        flags = [flag for o in self._of(method) for flag in o.penetrating]
        return sum(flags) / len(flags) if flags else 0.0

    def fraction_by_layout(self, method: str, bucket: str) -> list[float]:
        values = []
        for layout in self.layouts:
            chosen = [o for o in self._of(method) if o.layout == layout]
            total = len(chosen) * self.num_grasps
            values.append(sum(o.held_over.get(bucket, 0) for o in chosen) / total if total else 0)
        return values

    @property
    def picture_layout(self) -> int:
        """The layout the report's per-target pictures show: the run's first."""
        return self.layouts[0]

    def targets(self) -> list[str]:
        """The targets in the order the run met them."""
        return list(dict.fromkeys(o.target for o in self.outcomes))

    def fraction_by_target(self, method: str, bucket: str) -> dict[str, float]:
        """Held > bucket seconds of each target's grasps over all layouts (a failed
        request counts 0), for the targets `method` was run on."""
        fractions = {}
        for target in self.targets():
            chosen = [o for o in self._of(method) if o.target == target]
            if chosen:
                held = sum(o.held_over.get(bucket, 0) for o in chosen)
                fractions[target] = held / (len(chosen) * self.num_grasps)
        return fractions

    def stage_medians(self, method: str) -> dict[str, float]:
        stages: dict[str, list[float]] = {}
        for outcome in self._of(method):
            for stage, seconds in outcome.timings_s.items():
                stages.setdefault(stage, []).append(seconds)
        return {stage: statistics.median(values) for stage, values in sorted(stages.items())}

    def methods(self) -> list[str]:
        return [m for m in ALL_METHODS if self._of(m)] + sorted(
            {o.method for o in self.outcomes} - set(ALL_METHODS)
        )

    def to_json(self) -> dict:
        return {
            "layouts": self.layouts,
            "num_grasps": self.num_grasps,
            "wall_s": self.wall_s,
            "summary": {
                method: {
                    **{f"held_over_{b}s": self.fraction(method, b) for b in BUCKETS},
                    "by_layout_held_over_3s": self.fraction_by_layout(method, "3"),
                    "held_over_3s_clear": self.fraction_clear(method),
                    "pregrasp_penetration": self.fraction_penetrating(method),
                    "stage_medians_s": self.stage_medians(method),
                }
                for method in self.methods()
            },
            "outcomes": [asdict(o) for o in self.outcomes],
        }

    def write_json(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=2))


# Layouts 0..MAX_LAYOUT - 1 keep every test scene's seed below the perception model's
# training seeds (`lensdff.perception.training.TRAINING_SEED_MIN`; a test checks it).
MAX_LAYOUT = 900


# Layout k of a scene (test or demo) has seed `scene seed + LAYOUT_SEED_STEP * k`.
LAYOUT_SEED_STEP = 100


def layout_seed(scene: TestScene, layout: int) -> int:
    """Scene seed of a layout: the same objects, placed differently for each layout."""
    return scene.seed + LAYOUT_SEED_STEP * layout


def parse_layouts(text: str, limit: int) -> tuple[int, ...]:
    """A `--layouts` argument: "3" -> (0, 1, 2); "3,5" -> (3, 5); "3-5" -> (3, 4, 5); each
    layout in 0..limit - 1, none twice (argparse.ArgumentTypeError otherwise)."""
    try:
        if "," in text:
            layouts = tuple(int(part) for part in text.split(","))
        elif "-" in text.strip("-"):
            first, last = (int(part) for part in text.split("-"))
            layouts = tuple(range(first, last + 1))
        else:
            layouts = tuple(range(int(text)))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--layouts takes a count (3), a list (3,4) or a range (3-7), got {text!r}"
        ) from None
    if (
        not layouts
        or min(layouts) < 0
        or max(layouts) >= limit
        or len(set(layouts)) != len(layouts)
    ):
        raise argparse.ArgumentTypeError(
            f"--layouts must name at least one layout in 0..{limit - 1}, none twice, got {text!r}"
        )
    return layouts


def run_target(
    client: Client,
    scene: Scene,
    target: TestTarget,
    method: str,
    views: ObserveReply,
    *,
    layout: int,
    num_grasps: int,
    seed: int,
    timeout_s: float,
) -> TargetOutcome:
    outcome = TargetOutcome(
        method, layout, scene.seed, target.object_name, target.primitive, target.prompt
    )
    started = time.perf_counter()
    try:
        reply = client.request(
            "planner",
            "grasp",
            GraspRequest(
                prompt=target.prompt,
                primitive=target.primitive,  # type: ignore[arg-type]
                observations=views.observations,
                num_grasps=num_grasps,
                mode=method if method in ("none", "enhance") else "lensdff",  # type: ignore[arg-type]
                seed=seed,
                table_z_m=scene.table_height_m,
                sampler_only=method == "sampler",
                fuse_views=method == "lensdff_multiview",
                collision=False if method == "lensdff_no_collision" else None,
                demo_view=0 if method == "lensdff_single_view_demo" else None,
                retrieval="language" if method == "lensdff_language_retrieval" else None,
            ),
            timeout_s=timeout_s,
        )
        assert isinstance(reply, GraspReply)
        round_trip = time.perf_counter() - started
        outcome.view_index = reply.view_index
        outcome.demo_id = reply.demo_id
        outcome.similarity = reply.similarity
        outcome.timings_s = dict(reply.timings_s)
        outcome.timings_s["round_trip"] = round_trip  # what the caller waited
        # On the wire: the caller's round trip beyond the planner's own time, and the
        # planner's calls to perception and distill beyond theirs.
        outcome.timings_s["transport"] = max(
            0.0, round_trip - reply.timings_s.get("total", round_trip)
        ) + reply.timings_s.get("transport", 0.0)
        started = time.perf_counter()
        evaluated = client.request(
            "evaluator",
            "evaluate",
            EvaluateRequest(scene=scene, target=target.object_name, grasps=reply.grasps),
            timeout_s=timeout_s,
        )
        assert isinstance(evaluated, EvaluateReply)
        outcome.timings_s["evaluation"] = time.perf_counter() - started
    except LensdffError as error:
        outcome.error = f"{error.code}: {error.message}"
        return outcome
    if reply.grasps:
        best = reply.grasps[0].model_dump(mode="python")
        for name in ("T_world_palm", "joints_pre_rad", "joints_target_rad"):
            best[name] = best[name].tolist()
        outcome.best_grasp = best
    outcome.held_s = [r.held_s for r in evaluated.results]
    outcome.held_over = {
        b: sum(bool(r.held_over_s.get(b)) for r in evaluated.results) for b in BUCKETS
    }
    outcome.penetrating = [r.pregrasp_penetration for r in evaluated.results]
    outcome.held_clear = sum(
        bool(r.held_over_s.get("3")) and not r.pregrasp_penetration for r in evaluated.results
    )
    return outcome


def run_benchmark(
    client: Client,
    methods: Sequence[str] = METHODS,
    *,
    scenes: Iterable[TestScene] = TEST_SCENES,
    layouts: Sequence[int] = (0,),
    num_grasps: int = 10,
    timeout_s: float = 300.0,
    progress: Callable[[TargetOutcome], None] | None = None,
    targets: Collection[str] | None = None,
) -> BenchmarkResult:
    """Every method on every target of `scenes` in each layout; with `targets`, only the
    targets so named (their scenes still hold all three objects)."""
    started = time.perf_counter()
    outcomes = []
    built: dict[int, Scene] = {}
    for layout in layouts:
        for test_scene in scenes:
            seed = layout_seed(test_scene, layout)
            scene = scene_of(client, seed, test_scene.objects)
            built[seed] = scene
            for target in test_scene.targets:
                if targets is not None and target.object_name not in targets:
                    continue
                views = client.request(
                    "evaluator",
                    "observe",
                    ObserveRequest(scene=scene, view_set="test", target=target.object_name),
                    timeout_s=timeout_s,
                )
                assert isinstance(views, ObserveReply)
                for method in methods:
                    outcome = run_target(
                        client,
                        scene,
                        target,
                        method,
                        views,
                        layout=layout,
                        num_grasps=num_grasps,
                        seed=seed,
                        timeout_s=timeout_s,
                    )
                    outcomes.append(outcome)
                    if progress is not None:
                        progress(outcome)
    return BenchmarkResult(
        outcomes, list(layouts), num_grasps, time.perf_counter() - started, built
    )
