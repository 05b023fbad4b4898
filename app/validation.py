"""`lensdff tune demos`: how well each demo transfers, for distill's "validated" retrieval.

The paper retrieves, among the demos of the requested primitive, the one whose grasp
feature is most cosine-similar to the test prompt. With this project's embedded
vision-language model that choice is barely better than chance, while some demos transfer
far better than others to every object (docs/benchmark.md, "Demo retrieval"). So each
demo is measured the way `lensdff tune tau` measures tau, in simulation and on the demo
objects only (never a test object): for every demo spec of the demo's primitive on
*another* object, in each validation layout, the planner's `grasp` is asked with that demo
named (`GraspRequest.demo_id`), the grasps are evaluated, and the demo's tally is how many
of all those grasps held > 3 s. Demos of one primitive whose tallies are too close to
tell apart (`close_to_leader`) are then measured together on more layouts, one at a time,
until they are not or no validation layout is left. The tallies go to the demo store
(`demos/validation`), where "validated" retrieval ranks by them (services/distill/domain.py
`retrieve`).

A tally measures the demo with the planner and evaluator as configured when it was made:
run `lensdff tune demos` again after changing them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from lensdff.app.bench import LAYOUT_SEED_STEP, parse_layouts
from lensdff.app.plan import DEMO_SCENES, TEST_SCENE_SEED, DemoScene, DemoSpec
from lensdff.app.record import HOLD_BUCKET, scene_of
from lensdff.shared.client import Client
from lensdff.shared.errors import LensdffError
from lensdff.shared.messages import (
    DemoSummary,
    DemoValidationReply,
    DemoValidationRequest,
    EvaluateReply,
    EvaluateRequest,
    GraspReply,
    GraspRequest,
    ObserveReply,
    ObserveRequest,
    Scene,
)
from tqdm import tqdm

# Layout k of a demo scene has seed `scene.seed + LAYOUT_SEED_STEP * k`, as the test
# layouts; they must stay below the test scenes' seeds.
MAX_VALIDATION_LAYOUT = (TEST_SCENE_SEED - 1 - max(s.seed for s in DEMO_SCENES)) // LAYOUT_SEED_STEP
VALIDATION_LAYOUTS = (0, 1)  # the demo scenes as recorded, and one other placement
# Every demo is measured on at least this many grasps: a demo whose primitive has few
# other specs (hook: 2 targets, 20 grasps a layout) gets layouts beyond the given ones,
# 2, 3, ..., until it has. At 40 grasps two demos near 50 % differ by +-11 % (one standard
# error) from noise alone; at 100, +-7 %.
MIN_VALIDATION_GRASPS = 100
# After that, the demos of a primitive whose rate is within this many standard errors of
# the leader's (of the difference of the two rates) get the next layout too, round after
# round, until no other is that close or MAX_VALIDATION_LAYOUT is reached. Two tripod
# demos once led by 64 against 61 of 120 grasps (0.4 standard errors): which was
# retrieved came down to three grasps. 0 turns the extra rounds off.
SEPARATION_STANDARD_ERRORS = 1.0


@dataclass
class Tally:
    demo: DemoSummary
    held: int = 0
    grasps: int = 0
    targets: int = 0  # validation (layout, object) pairs it was tried on
    errors: int = 0  # requests that failed (their grasps count as not held)
    layouts: set[int] = field(default_factory=set)  # the validation layouts it was tried in

    @property
    def rate(self) -> float:
        return self.held / self.grasps if self.grasps else 0.0


@dataclass(frozen=True)
class Job:
    """One validation target and the demos to try on it."""

    scene: DemoScene
    spec: DemoSpec
    layout: int
    demos: tuple[DemoSummary, ...]


def is_target_of(spec: DemoSpec, demo: DemoSummary) -> bool:
    """Whether `spec` validates `demo`: a spec of its primitive on another object."""
    return spec.primitive == demo.primitive and spec.object_name != demo.object_name


def demo_layouts(
    demo: DemoSummary, layouts: Sequence[int], num_grasps: int, min_grasps: int
) -> tuple[int, ...]:
    """The validation layouts of `demo`: `layouts`, then the next ones above the highest
    until its targets (`is_target_of`) give it `min_grasps` grasps of `num_grasps` each,
    as far as MAX_VALIDATION_LAYOUT allows."""
    targets = sum(is_target_of(spec, demo) for scene in DEMO_SCENES for spec in scene.demos)
    per_layout = targets * num_grasps
    if per_layout == 0:
        return tuple(layouts)
    needed = -(-min_grasps // per_layout)  # ceiling
    more = range(max(layouts) + 1, MAX_VALIDATION_LAYOUT + 1)
    return tuple(layouts) + tuple(more)[: max(0, needed - len(layouts))]


def jobs_for(
    demos: Sequence[DemoSummary],
    layouts: Sequence[int],
    *,
    num_grasps: int = 10,
    min_grasps: int = MIN_VALIDATION_GRASPS,
) -> list[Job]:
    """Every (layout, demo spec) with the given demos of its primitive on other objects,
    each demo in its `demo_layouts`."""
    if not layouts:
        raise ValueError("validation needs at least one layout")
    for layout in layouts:
        if not 0 <= layout <= MAX_VALIDATION_LAYOUT:
            raise ValueError(f"validation layout {layout} not in 0..{MAX_VALIDATION_LAYOUT}")
    each = {d.demo_id: demo_layouts(d, layouts, num_grasps, min_grasps) for d in demos}
    jobs = []
    for layout in sorted(set().union(*each.values())):
        for scene in DEMO_SCENES:
            for spec in scene.demos:
                tried = tuple(
                    d for d in demos if is_target_of(spec, d) and layout in each[d.demo_id]
                )
                if tried:
                    jobs.append(Job(scene, spec, layout, tried))
    return jobs


def grasp_and_count(
    client: Client, scene: Scene, target: str, request: GraspRequest, timeout_s: float
) -> tuple[GraspReply, int]:
    """Ask `grasp`, evaluate its grasps on `target`; the reply and how many held > 3 s."""
    reply = client.request("planner", "grasp", request, timeout_s=timeout_s)
    assert isinstance(reply, GraspReply)
    evaluated = client.request(
        "evaluator",
        "evaluate",
        EvaluateRequest(scene=scene, target=target, grasps=reply.grasps),
        timeout_s=timeout_s,
    )
    assert isinstance(evaluated, EvaluateReply)
    return reply, sum(bool(r.held_over_s.get(HOLD_BUCKET)) for r in evaluated.results)


def rate_gap_standard_error(a: Tally, b: Tally) -> float:
    """Standard error of the difference of two tallies' rates, from their pooled rate (the
    two-proportion test's): sqrt(p (1 - p) (1 / n_a + 1 / n_b)). inf if either has none."""
    if not a.grasps or not b.grasps:
        return math.inf
    pooled = (a.held + b.held) / (a.grasps + b.grasps)
    return math.sqrt(pooled * (1.0 - pooled) * (1.0 / a.grasps + 1.0 / b.grasps))


def close_to_leader(tallies: Sequence[Tally], standard_errors: float) -> list[Tally]:
    """Of one primitive's tallies, the leader (highest rate; the first of equals) and every
    other whose rate is within `standard_errors` standard errors of the leader's
    (`rate_gap_standard_error`); [] if no other is that close, or with fewer than two."""
    measured = [t for t in tallies if t.grasps]
    if len(measured) < 2 or standard_errors <= 0:
        return []
    leader = max(measured, key=lambda t: t.rate)
    close = [
        t
        for t in measured
        if t is not leader
        and leader.rate - t.rate < standard_errors * rate_gap_standard_error(leader, t)
    ]
    return [leader, *close] if close else []


def separating_jobs(
    tallies: dict[str, Tally], num_grasps: int, standard_errors: float
) -> list[Job]:
    """The next round of validation: for each primitive whose demos are `close_to_leader`,
    those demos in the layout after the highest any of them was tried in (none for a
    primitive past MAX_VALIDATION_LAYOUT)."""
    by_primitive: dict[str, list[Tally]] = {}
    for tally in tallies.values():
        by_primitive.setdefault(tally.demo.primitive, []).append(tally)
    jobs = []
    for group in by_primitive.values():
        close = close_to_leader(group, standard_errors)
        if not close:
            continue
        layout = max((layout for t in close for layout in t.layouts), default=-1) + 1
        if layout <= MAX_VALIDATION_LAYOUT:
            demos = [t.demo for t in close]
            jobs += jobs_for(demos, (layout,), num_grasps=num_grasps, min_grasps=0)
    return jobs


def _validate_job(
    client: Client,
    job: Job,
    tallies: dict[str, Tally],
    num_grasps: int,
    timeout_s: float,
    progress: Callable[[Tally, int], None] | None,
) -> None:
    """Plan and evaluate `job`'s target with each of its demos, adding to their tallies."""
    scene = scene_of(
        client, job.scene.seed + LAYOUT_SEED_STEP * job.layout, list(job.scene.objects)
    )
    views = client.request(
        "evaluator",
        "observe",
        ObserveRequest(scene=scene, view_set="test", target=job.spec.object_name),
        timeout_s=timeout_s,
    )
    assert isinstance(views, ObserveReply)
    for demo in job.demos:
        tally = tallies[demo.demo_id]
        held = 0
        try:
            request = GraspRequest(
                prompt=job.spec.prompt,
                primitive=job.spec.primitive,  # type: ignore[arg-type]
                observations=views.observations,
                num_grasps=num_grasps,
                table_z_m=scene.table_height_m,
                demo_id=demo.demo_id,
            )
            _, held = grasp_and_count(client, scene, job.spec.object_name, request, timeout_s)
        except LensdffError:
            tally.errors += 1
        tally.held += held
        tally.grasps += num_grasps
        tally.targets += 1
        tally.layouts.add(job.layout)
        if progress is not None:
            progress(tally, held)


def validate_demos(
    client: Client,
    demos: Sequence[DemoSummary],
    *,
    num_grasps: int = 10,
    layouts: Sequence[int] = VALIDATION_LAYOUTS,
    min_grasps: int = MIN_VALIDATION_GRASPS,
    standard_errors: float = SEPARATION_STANDARD_ERRORS,
    timeout_s: float = 300.0,
    progress: Callable[[Tally, int], None] | None = None,
    more: Callable[[int], None] | None = None,
) -> dict[str, Tally]:
    """demo_id -> its tally over the validation targets (`jobs_for`), then over the rounds
    of `separating_jobs` while some are too close to tell apart; `progress(tally, held)`
    after each request, `more(requests)` before each extra round. A failed request (e.g.
    the object not found in any view) counts its grasps as not held, as the benchmark does."""
    tallies = {d.demo_id: Tally(d) for d in demos}
    jobs = jobs_for(demos, layouts, num_grasps=num_grasps, min_grasps=min_grasps)
    while jobs:
        for job in jobs:
            _validate_job(client, job, tallies, num_grasps, timeout_s, progress)
        jobs = separating_jobs(tallies, num_grasps, standard_errors)
        if jobs and more is not None:
            more(sum(len(job.demos) for job in jobs))
    return tallies


def run_validation(
    client: Client,
    demos: list[DemoSummary],
    num_grasps: int,
    layouts: tuple[int, ...],
    min_grasps: int = MIN_VALIDATION_GRASPS,
    standard_errors: float = SEPARATION_STANDARD_ERRORS,
) -> dict[str, Tally]:
    """`validate_demos` with a progress bar over the requests (extended by each round for
    demos too close to tell apart)."""
    jobs = jobs_for(demos, layouts, num_grasps=num_grasps, min_grasps=min_grasps)
    total = sum(len(job.demos) for job in jobs)
    with tqdm(total=total, desc="validating demos", unit="request") as bar:

        def update(tally: Tally, held: int) -> None:
            bar.set_postfix_str(f"{tally.demo.demo_id} held {held}/{num_grasps}")
            bar.update()

        def extend(requests: int) -> None:
            bar.total += requests
            bar.refresh()

        return validate_demos(
            client,
            demos,
            num_grasps=num_grasps,
            layouts=layouts,
            min_grasps=min_grasps,
            standard_errors=standard_errors,
            progress=update,
            more=extend,
        )


def store_tallies(client: Client, tallies: dict[str, Tally], timeout_s: float = 60.0) -> None:
    for tally in tallies.values():
        if tally.grasps:
            reply = client.request(
                "distill",
                "demos/validation",
                DemoValidationRequest(
                    demo_id=tally.demo.demo_id, held=tally.held, grasps=tally.grasps
                ),
                timeout_s=timeout_s,
            )
            assert isinstance(reply, DemoValidationReply)


def needing_validation(demos: Sequence[DemoSummary]) -> list[DemoSummary]:
    """Demos without a tally whose primitive has a choice (two or more demos): retrieval
    among one demo needs none."""
    by_primitive: dict[str, int] = {}
    for demo in demos:
        by_primitive[demo.primitive] = by_primitive.get(demo.primitive, 0) + 1
    return [d for d in demos if d.validation_grasps is None and by_primitive[d.primitive] > 1]


def tally_table(tallies: dict[str, Tally]) -> str:
    lines = [f"{'demo':<36} {'primitive':<12} {'held':>5} {'grasps':>7} {'rate':>7} {'layouts':>7}"]
    for tally in sorted(tallies.values(), key=lambda t: (t.demo.primitive, -t.rate)):
        rate = f"{100 * tally.rate:5.1f} %" if tally.grasps else "      -"
        lines.append(
            f"{tally.demo.demo_id:<36} {tally.demo.primitive:<12} {tally.held:>5} "
            f"{tally.grasps:>7} {rate:>7} {len(tally.layouts):>7}"
            + (f"  ({tally.errors} failed)" if tally.errors else "")
        )
    return "\n".join(lines)


def tally_chart(tallies: dict[str, Tally], path: Path) -> Path:
    """A bar per demo, grouped by primitive: the fraction of its validation grasps held."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(
        (t for t in tallies.values() if t.grasps),
        key=lambda t: (t.demo.primitive, -t.rate),
    )
    primitives = sorted({t.demo.primitive for t in rows})
    colours = {p: plt.get_cmap("tab10")(k) for k, p in enumerate(primitives)}
    fig, ax = plt.subplots(figsize=(7, 0.32 * len(rows) + 1.2), dpi=120)
    rates = [100 * t.rate for t in rows]
    ax.barh(range(len(rows)), rates, color=[colours[t.demo.primitive] for t in rows])
    for k, tally in enumerate(rows):
        ax.text(rates[k] + 1, k, f"{tally.held}/{tally.grasps}", va="center", fontsize=7)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([f"{t.demo.object_name} ({t.demo.primitive})" for t in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("validation grasps held > 3 s (%)")
    ax.set_title("demos on the other demo objects (lensdff tune demos)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def validation_layouts_arg(text: str) -> tuple[int, ...]:
    """`--layouts` of `lensdff tune demos`: a count (2: layouts 0, 1), a list or a range."""
    return parse_layouts(text, MAX_VALIDATION_LAYOUT + 1)
