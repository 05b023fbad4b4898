"""`lensdff tune tau`: choose Eq. 2's threshold by grasp success in simulation (real2sim).
(`lensdff tune demos`, each demo's validation tally: app/validation.py.)

The validation split is the demo objects only (never a test object): each demo object is
grasped, prompted as in its demo, with the demos of the *other* objects (its own are
excluded from retrieval). Tau only decides, per target, which language vectors alignment
uses: each side its own (s >= tau) or both the fused one (s < tau). So every validation
target is run once each way (tau = -1 forces "own", tau = 1 forces "fused"), and the
success for any tau is read off exactly: sum over targets of the outcome of the branch
that tau picks for that target's s. The best tau goes to the distill service (its `tau`
verb, which keeps it in `<data dir>/tau.json`), used from its next request on.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lensdff.app.main_job import ensure_demos, pipeline_client, usable_demos
from lensdff.app.plan import demo_specs
from lensdff.app.record import scene_of
from lensdff.app.validation import (
    MIN_VALIDATION_GRASPS,
    SEPARATION_STANDARD_ERRORS,
    VALIDATION_LAYOUTS,
    grasp_and_count,
    run_validation,
    store_tallies,
    tally_chart,
    tally_table,
    validation_layouts_arg,
)
from lensdff.shared.client import Client
from lensdff.shared.errors import LensdffError
from lensdff.shared.messages import (
    GraspRequest,
    Health,
    ObserveReply,
    ObserveRequest,
    TauReply,
    TauRequest,
)
from tqdm import tqdm

TAU_GRID = tuple(round(t, 2) for t in np.arange(0.0, 1.0001, 0.05))


@dataclass
class ValidationOutcome:
    object_name: str
    primitive: str
    similarity: float | None  # s of the retrieved demo's prompt and this prompt
    held_own: int  # grasps held > 3 s with each side's own language vector
    held_fused: int  # ... with the fused vector on both sides
    grasps: int
    error: str | None = None


def validate(client: Client, num_grasps: int, timeout_s: float = 300.0) -> list[ValidationOutcome]:
    outcomes = []
    for demo_scene, spec in tqdm(demo_specs(), desc="validation targets", unit="target"):
        scene = scene_of(client, demo_scene.seed, list(demo_scene.objects))
        views = client.request(
            "evaluator",
            "observe",
            ObserveRequest(scene=scene, view_set="test", target=spec.object_name),
            timeout_s=timeout_s,
        )
        assert isinstance(views, ObserveReply)
        common = dict(
            prompt=spec.prompt,
            primitive=spec.primitive,
            observations=views.observations,
            num_grasps=num_grasps,
            table_z_m=scene.table_height_m,
            exclude_objects=[spec.object_name],
        )
        try:
            own, held_own = grasp_and_count(
                client, scene, spec.object_name, GraspRequest(**common, tau=-1.0), timeout_s
            )
            _, held_fused = grasp_and_count(
                client, scene, spec.object_name, GraspRequest(**common, tau=1.0), timeout_s
            )
        except LensdffError as error:
            outcomes.append(
                ValidationOutcome(spec.object_name, spec.primitive, None, 0, 0, 0, error.message)
            )
            continue
        outcomes.append(
            ValidationOutcome(
                spec.object_name, spec.primitive, own.similarity, held_own, held_fused, num_grasps
            )
        )
    return outcomes


def success_curve(outcomes: list[ValidationOutcome]) -> list[tuple[float, float]]:
    """(tau, fraction held > 3 s) over the grid, from the per-target own/fused outcomes."""
    usable = [(o.similarity, o) for o in outcomes if o.error is None and o.similarity is not None]
    total = sum(o.grasps for _, o in usable)
    curve = []
    for tau in TAU_GRID:
        held = sum(o.held_own if similarity >= tau else o.held_fused for similarity, o in usable)
        curve.append((tau, held / total if total else 0.0))
    return curve


def best_tau(curve: list[tuple[float, float]], current: float) -> float:
    """Highest success; among equals the one nearest the current value (no change for noise)."""
    top = max(value for _, value in curve)
    return min((tau for tau, value in curve if value == top), key=lambda t: abs(t - current))


def standard_errors_arg(text: str) -> float:
    """--separate: a finite number of standard errors, 0 or more."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(
            f"--separate takes a number of standard errors, 0 or more; got {text!r}"
        )
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "what",
        choices=["tau", "demos"],
        help="tau: Eq. 2's threshold; demos: each demo's validation tally for retrieval",
    )
    parser.add_argument(
        "--grasps", type=int, default=10, help="grasps per target (and branch, for tau)"
    )
    parser.add_argument(
        "--layouts",
        type=validation_layouts_arg,
        default=VALIDATION_LAYOUTS,
        help="demos: validation layouts of the demo scenes, a count, list or range (default 0,1)",
    )
    parser.add_argument(
        "--min-grasps",
        type=int,
        default=MIN_VALIDATION_GRASPS,
        help="demos: validation grasps each demo gets at least, with layouts beyond"
        f" --layouts where its primitive has few targets (default {MIN_VALIDATION_GRASPS};"
        " 0: --layouts only)",
    )
    parser.add_argument(
        "--separate",
        type=standard_errors_arg,
        default=SEPARATION_STANDARD_ERRORS,
        metavar="SE",
        help="demos: measure the demos of a primitive within SE standard errors of its"
        " leader's rate on more layouts, one round at a time, until they are apart or no"
        f" layout is left (default {SEPARATION_STANDARD_ERRORS:g}; 0: no extra rounds)",
    )
    parser.add_argument(
        "--chart",
        type=Path,
        default=Path("report/demo-validation.png"),
        help="demos: where to draw the tallies",
    )
    parser.add_argument("--run-dir", type=Path, default=None, help="default ~/.lensdff/stack")
    parser.add_argument("--dry-run", action="store_true", help="print the results, write nothing")
    parser.add_argument(
        "--retry-demos",
        action="store_true",
        help="search again the demo specs that found no holding grasp before",
    )


def tune_demos(args: argparse.Namespace) -> int:
    """Validate every usable demo, print the tallies, store them unless --dry-run."""
    with pipeline_client(args) as client:
        for note in ensure_demos(client, full=True, retry_failed=args.retry_demos):
            print(note, flush=True)
        demos, _ = usable_demos(client)
        tallies = run_validation(
            client,
            demos,
            args.grasps,
            args.layouts,
            min_grasps=args.min_grasps,
            standard_errors=args.separate,
        )
        if not args.dry_run:
            store_tallies(client, tallies)
    print(tally_table(tallies))
    print(f"chart: {tally_chart(tallies, args.chart)}")
    if not args.dry_run:
        print(f"stored {len(tallies)} tallies; retrieval ranks by them from the next request")
    held, grasps = sum(t.held for t in tallies.values()), sum(t.grasps for t in tallies.values())
    print(f"demos={len(tallies)} validation_grasps={grasps} held={held}")
    return 0


def main(args: argparse.Namespace) -> int:
    if args.what == "demos":
        return tune_demos(args)
    with pipeline_client(args) as client:
        for note in ensure_demos(client, full=True, retry_failed=args.retry_demos):
            print(note, flush=True)
        perception = client.request("perception", "health")
        assert isinstance(perception, Health)
        backend = perception.backends["vision_language"]
        current = client.request("distill", "tau", TauRequest(backend=backend))
        assert isinstance(current, TauReply)
        outcomes = validate(client, args.grasps)
        print(f"{'object':<16} {'primitive':<12} {'s':>6} {'own':>5} {'fused':>6}")
        for o in outcomes:
            s = "" if o.similarity is None else f"{o.similarity:.3f}"
            print(
                f"{o.object_name:<16} {o.primitive:<12} {s:>6} {o.held_own:>5} {o.held_fused:>6}"
                + (f"  ({o.error})" if o.error else "")
            )
        curve = success_curve(outcomes)
        print("tau   held>3s")
        for tau, value in curve:
            print(f"{tau:4.2f}  {100 * value:5.1f} %  " + "#" * round(40 * value))
        chosen = best_tau(curve, current.tau)
        print(f"best tau for {current.backend}: {chosen:.2f} (was {current.tau:.2f})")
        if not args.dry_run:
            stored = client.request("distill", "tau", TauRequest(backend=backend, tau=chosen))
            assert isinstance(stored, TauReply)
            print(
                f"distill stored tau {stored.tau:.2f} for {stored.backend}"
                "; used from its next request"
            )
    print(f"tau={chosen:.2f} previous_tau={current.tau:.2f} targets={len(outcomes)}")
    return 0
