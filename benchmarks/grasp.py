"""Grasp benchmark: `grasp` requests over a live local stack, the planner with today's
settings and with others, the same scenes, seeds and demos, judged by the evaluator.

    python benchmarks/grasp.py [--scenes test|demo] [--layouts 4] [--grasps 10]
                               [--targets NAME,...] [--arm 'NAME:VAR=VALUE;...'] [--home DIR]

It starts a stack of its own (router + the four services as processes, a free port, its
own prefix and run dir) and stops it at the end; the demos come from `--home`'s store
(default: a new one in the run dir), the quick demo set's demo of each primitive the
targets need recorded there if it lacks one.
Each arm is a planner environment: `before` is the planner without successive halving
(`LENSDFF_PLANNER_HALVING_RUNGS=`, every initial grasp optimised all its iterations),
`after` the shipped defaults; `--arm` adds others. The planner is restarted for each arm
and layout, the arms' order alternating by layout; every arm plans the same targets in
the same views with the same seeds, and every grasp it returns is evaluated.

- `--scenes test`: the simulation benchmark's test scenes (12 targets per layout, no demo
  object among them): for reporting.
- `--scenes demo`: the demo scenes' objects with the primitives of their demo specs, at
  layouts 2 and up (validation uses 0 and 1): training objects, for choosing settings.

Then, with the `after` planner, two requests at once against the same two one after the
other (`concurrent_over_sequential`, the median ratio of the pairs' wall times).

Last line: `grasp_s_median_before=... grasp_s_median=... held3s_before=... held3s=...
grasps=... optimisation_s_median_before=... optimisation_s_median=...
concurrent_over_sequential=...` (grasp_s: a `grasp` request's round trip; the held3s of
each arm over the grasps asked for, `grasps` per arm), plus `<arm>_...` for extra arms.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from lensdff.app.bench import TargetOutcome, layout_seed, run_target
from lensdff.app.main_job import ensure_demos
from lensdff.app.plan import DEMO_SCENES, TEST_SCENES, TestTarget
from lensdff.app.record import scene_of
from lensdff.app.stack import LocalStack, free_port
from lensdff.shared.client import Client
from lensdff.shared.messages import GraspRequest, ObserveReply, ObserveRequest, Scene
from tqdm import tqdm

ARMS: dict[str, dict[str, str]] = {
    "before": {"LENSDFF_PLANNER_HALVING_RUNGS": ""},
    "after": {},
}
# Demo scenes' layouts for choosing settings: validation (app.validation) uses 0 and 1.
FIRST_DEMO_LAYOUT = 2
TIMEOUT_S = 300.0


def arm_arg(text: str) -> tuple[str, dict[str, str]]:
    """`--arm 'name:VAR=VALUE;VAR=VALUE'` -> (name, environment)."""
    name, _, assignments = text.partition(":")
    env = {}
    for item in filter(None, assignments.split(";")):
        variable, equals, value = item.partition("=")
        if not equals or not variable.startswith("LENSDFF_"):
            raise argparse.ArgumentTypeError(
                f"--arm takes NAME:LENSDFF_VAR=VALUE;..., got {text!r}"
            )
        env[variable] = value
    if not name or name in ARMS:
        raise argparse.ArgumentTypeError(f"--arm needs a new name, got {name!r}")
    return name, env


def cases(
    client: Client, scenes: str, layouts: int, targets: set[str] | None
) -> list[tuple[int, Scene, TestTarget, ObserveReply]]:
    """(layout, scene, target, its test views) for every target planned."""
    chosen = []
    for k in range(layouts):
        if scenes == "test":
            groups = [(layout_seed(s, k), list(s.objects), list(s.targets)) for s in TEST_SCENES]
        else:
            layout = FIRST_DEMO_LAYOUT + k
            groups = [
                (
                    s.seed + 100 * layout,
                    list(s.objects),
                    [TestTarget(d.object_name, d.primitive, d.prompt) for d in s.demos],
                )
                for s in DEMO_SCENES
            ]
        for seed, objects, group in groups:
            scene = scene_of(client, seed, objects)
            for target in group:
                if targets is not None and target.object_name not in targets:
                    continue
                views = client.request(
                    "evaluator",
                    "observe",
                    ObserveRequest(scene=scene, view_set="test", target=target.object_name),
                    timeout_s=TIMEOUT_S,
                )
                assert isinstance(views, ObserveReply)
                chosen.append((k, scene, target, views))
    return chosen


def restart_planner(stack: LocalStack, env: dict[str, str]) -> None:
    """The stack's planner again, with the planner variables of `env` only."""
    stack.kill("planner", signal.SIGTERM)
    stack.env = {k: v for k, v in stack.env.items() if not k.startswith("LENSDFF_PLANNER_")}
    stack.env.update(env)
    stack.start("planner")
    stack.wait_healthy(timeout_s=120.0, services=["planner"])


def grasp_request(
    scene: Scene, target: TestTarget, views: ObserveReply, grasps: int
) -> GraspRequest:
    return GraspRequest(
        prompt=target.prompt,
        primitive=target.primitive,  # type: ignore[arg-type]
        observations=views.observations,
        num_grasps=grasps,
        seed=scene.seed,
        table_z_m=scene.table_height_m,
    )


def concurrency(stack: LocalStack, requests: list[GraspRequest]) -> float:
    """Median over pairs of requests of (both at once) / (one after the other)."""
    ratios = []
    with stack.connect() as first, stack.connect() as second:
        for a, b in zip(requests[::2], requests[1::2], strict=False):
            started = time.perf_counter()
            first.request("planner", "grasp", a, timeout_s=TIMEOUT_S)
            first.request("planner", "grasp", b, timeout_s=TIMEOUT_S)
            sequential = time.perf_counter() - started
            other = threading.Thread(
                target=second.request, args=("planner", "grasp", b), kwargs={"timeout_s": TIMEOUT_S}
            )
            started = time.perf_counter()
            other.start()
            first.request("planner", "grasp", a, timeout_s=TIMEOUT_S)
            other.join()
            ratios.append((time.perf_counter() - started) / sequential)
    return statistics.median(ratios) if ratios else float("nan")


def summary(outcomes: list[TargetOutcome], grasps: int) -> dict[str, float]:
    asked = len(outcomes) * grasps
    held = sum(o.held_over.get("3", 0) for o in outcomes)
    timed = [o for o in outcomes if o.error is None]
    return {
        "grasp_s_median": statistics.median(o.timings_s["round_trip"] for o in timed),
        "optimisation_s_median": statistics.median(o.timings_s["optimisation"] for o in timed),
        "held3s": held / asked if asked else 0.0,
        "held0s": sum(o.held_over.get("0", 0) for o in outcomes) / asked if asked else 0.0,
        "grasps": asked,
        "errors": len(outcomes) - len(timed),
    }


def run(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    arms = dict(ARMS)
    arms.update(dict(args.arm))
    run_dir = Path(tempfile.mkdtemp(prefix="lensdff-grasp-bench-"))
    home = args.home or run_dir / "home"
    stack = LocalStack(
        run_dir,
        port=free_port(),
        prefix=f"grasp-bench-{os.getpid()}",
        env={"LENSDFF_HOME": str(home)},
    )
    outcomes: dict[str, list[TargetOutcome]] = {name: [] for name in arms}
    try:
        print(f"starting a stack in {run_dir} (demo store in {home}) ...", flush=True)
        stack.up(timeout_s=300.0)
        with stack.connect() as client:
            chosen = cases(client, args.scenes, args.layouts, args.targets)
            primitives = {target.primitive for _, _, target, _ in chosen}
            for note in ensure_demos(client, full=False, primitives=primitives):
                print(note, flush=True)
            print(
                f"{len(chosen)} targets x {len(arms)} arms, {args.grasps} grasps each", flush=True
            )
            bar = tqdm(total=len(chosen) * len(arms), desc="grasping", unit="target")
            names = list(arms)
            for k in range(args.layouts):
                order = names if k % 2 == 0 else names[::-1]
                for name in order:
                    restart_planner(stack, arms[name])
                    for layout, scene, target, views in chosen:
                        if layout != k:
                            continue
                        outcome = run_target(
                            client, scene, target, name, views, layout=layout,
                            num_grasps=args.grasps, seed=scene.seed, timeout_s=TIMEOUT_S,
                        )  # fmt: skip
                        outcomes[name].append(outcome)
                        bar.update(1)
                        bar.set_postfix_str(f"{name} {target.object_name}")
            bar.close()
            restart_planner(stack, arms["after"])
            # Two different requests per pair where there are enough targets.
            wanted = [chosen[i % len(chosen)] for i in range(2 * args.pairs)] if chosen else []
            pairs = [grasp_request(s, t, v, args.grasps) for _, s, t, v in wanted]
            ratio = concurrency(stack, pairs)
    finally:
        stack.down()
    figures = {name: summary(items, args.grasps) for name, items in outcomes.items()}
    figures["after"]["concurrent_over_sequential"] = ratio
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "figures": figures,
                    "outcomes": {n: [asdict(o) for o in v] for n, v in outcomes.items()},
                },
                indent=2,
            )
        )
    return figures


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", choices=("test", "demo"), default="test")
    parser.add_argument("--layouts", type=int, default=4, help="layouts 0..N-1 (demo: 2..N+1)")
    parser.add_argument("--grasps", type=int, default=10, help="grasps per target")
    parser.add_argument(
        "--targets",
        type=lambda text: {t.strip() for t in text.split(",") if t.strip()},
        default=None,
        help="only these objects as targets (comma-separated names)",
    )
    parser.add_argument(
        "--arm", type=arm_arg, action="append", default=[], help="'NAME:VAR=VALUE;...'"
    )
    parser.add_argument(
        "--pairs", type=int, default=4, help="request pairs for the concurrency figure"
    )
    parser.add_argument("--home", type=Path, default=None, help="LENSDFF_HOME of the demo store")
    parser.add_argument("--json", type=Path, default=None, help="write every outcome here")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the stack on SIGTERM too
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"cpus={os.cpu_count()} load_1min={load:.1f} scenes={args.scenes}", flush=True)
    figures = run(args)
    for name, values in figures.items():
        print(f"{name}: " + ", ".join(f"{k} {v:.3f}" for k, v in values.items()), flush=True)
    before, after = figures["before"], figures["after"]
    fields = {
        "grasp_s_median_before": before["grasp_s_median"],
        "grasp_s_median": after["grasp_s_median"],
        "held3s_before": before["held3s"],
        "held3s": after["held3s"],
        "grasps": after["grasps"],
        "optimisation_s_median_before": before["optimisation_s_median"],
        "optimisation_s_median": after["optimisation_s_median"],
        "concurrent_over_sequential": after["concurrent_over_sequential"],
    }
    for name, values in figures.items():
        if name not in ARMS:
            fields[f"{name}_grasp_s_median"] = values["grasp_s_median"]
            fields[f"{name}_held3s"] = values["held3s"]
    print(
        " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
