"""`lensdff tune demos`: how well each demo transfers, for distill's "validated" retrieval.

The paper retrieves, among the demos of the requested primitive, the one whose grasp
feature is most cosine-similar to the test prompt. With this project's embedded
vision-language model that choice is barely better than chance, while some demos transfer
far better than others to every object (docs/benchmark.md, "Demo retrieval"). So each
demo is measured the way `lensdff tune tau` measures tau, in simulation and on the demo
objects only (never a test object): for every demo spec of the demo's primitive on
*another* object, in each validation layout, the planner's `grasp` is asked with that demo
named (`GraspRequest.demo_id`), the grasps are evaluated, and the demo's tally is how many
of all those grasps held > 3 s. The tallies go to the demo store (`demos/validation`),
where "validated" retrieval ranks by them (services/distill/domain.py `retrieve`).

A tally measures the demo with the planner and evaluator as configured when it was made:
run `lensdff tune demos` again after changing them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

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
from lensdff.shared.pipeline.bench import LAYOUT_SEED_STEP, parse_layouts
from lensdff.shared.pipeline.plan import DEMO_SCENES, TEST_SCENE_SEED, DemoScene, DemoSpec
from lensdff.shared.pipeline.record import HOLD_BUCKET, scene_of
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


@dataclass
class Tally:
    demo: DemoSummary
    held: int = 0
    grasps: int = 0
    targets: int = 0  # validation (layout, object) pairs it was tried on
    errors: int = 0  # requests that failed (their grasps count as not held)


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


def validate_demos(
    client: Client,
    demos: Sequence[DemoSummary],
    *,
    num_grasps: int = 10,
    layouts: Sequence[int] = VALIDATION_LAYOUTS,
    min_grasps: int = MIN_VALIDATION_GRASPS,
    timeout_s: float = 300.0,
    progress: Callable[[Tally, int], None] | None = None,
) -> dict[str, Tally]:
    """demo_id -> its tally over the validation targets (`jobs_for`); `progress(tally,
    held)` after each request. A failed request (e.g. the object not found in any view)
    counts its grasps as not held, as the benchmark does."""
    tallies = {d.demo_id: Tally(d) for d in demos}
    for job in jobs_for(demos, layouts, num_grasps=num_grasps, min_grasps=min_grasps):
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
            if progress is not None:
                progress(tally, held)
    return tallies


def run_validation(
    client: Client,
    demos: list[DemoSummary],
    num_grasps: int,
    layouts: tuple[int, ...],
    min_grasps: int = MIN_VALIDATION_GRASPS,
) -> dict[str, Tally]:
    """`validate_demos` with a progress bar over the requests."""
    jobs = jobs_for(demos, layouts, num_grasps=num_grasps, min_grasps=min_grasps)
    total = sum(len(job.demos) for job in jobs)
    with tqdm(total=total, desc="validating demos", unit="request") as bar:

        def update(tally: Tally, held: int) -> None:
            bar.set_postfix_str(f"{tally.demo.demo_id} held {held}/{num_grasps}")
            bar.update()

        return validate_demos(
            client,
            demos,
            num_grasps=num_grasps,
            layouts=layouts,
            min_grasps=min_grasps,
            progress=update,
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
    lines = [f"{'demo':<36} {'primitive':<12} {'held':>5} {'grasps':>7} {'rate':>7}"]
    for tally in sorted(tallies.values(), key=lambda t: (t.demo.primitive, -t.held)):
        rate = f"{100 * tally.held / tally.grasps:5.1f} %" if tally.grasps else "      -"
        lines.append(
            f"{tally.demo.demo_id:<36} {tally.demo.primitive:<12} {tally.held:>5} "
            f"{tally.grasps:>7} {rate:>7}" + (f"  ({tally.errors} failed)" if tally.errors else "")
        )
    return "\n".join(lines)


def tally_chart(tallies: dict[str, Tally], path: Path) -> Path:
    """A bar per demo, grouped by primitive: the fraction of its validation grasps held."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(
        (t for t in tallies.values() if t.grasps),
        key=lambda t: (t.demo.primitive, -t.held / t.grasps),
    )
    primitives = sorted({t.demo.primitive for t in rows})
    colours = {p: plt.get_cmap("tab10")(k) for k, p in enumerate(primitives)}
    fig, ax = plt.subplots(figsize=(7, 0.32 * len(rows) + 1.2), dpi=120)
    rates = [100 * t.held / t.grasps for t in rows]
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
