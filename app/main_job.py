"""The main job (`lensdff run`) and the benchmark (`lensdff benchmark`, benchmarks/sim.py).

1. start the local stack (router + four services as processes), or use the one running;
   with `--connect` / `LENSDFF_ZENOH_CONNECT`, the stack behind that router instead (a
   compose stack, services on other hosts), which is neither started nor stopped;
2. make sure the demo store holds the demos the test targets need (record missing ones
   in simulation; they persist, so later runs load them);
3. for every test scene and target: render the test views, ask the planner's `grasp`
   endpoint (single view with fallback), run the grasps in the evaluator;
4. write the report (Markdown, JSON, success chart, pictures of grasps).
Everything crosses Zenoh exactly as it would across hosts.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Collection, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from lensdff.app.bench import (
    ALL_METHODS,
    MAX_LAYOUT,
    METHODS,
    BenchmarkResult,
    TargetOutcome,
    parse_layouts,
    run_benchmark,
)
from lensdff.app.failures import DemoFailures, failure_key
from lensdff.app.figures import field_pictures, grasp_pictures
from lensdff.app.plan import (
    TEST_SCENES,
    DemoScene,
    DemoSpec,
    demo_specs,
    quick_first,
)
from lensdff.app.record import (
    NoHoldingGraspError,
    RecordSettings,
    record_demo,
    scene_of,
)
from lensdff.app.report import success_table, write_report
from lensdff.app.stack import LocalStack, default_run_dir, free_port, port_in_use
from lensdff.app.validation import (
    VALIDATION_LAYOUTS,
    needing_validation,
    run_validation,
    store_tallies,
)
from lensdff.shared.client import Client
from lensdff.shared.config import runtime_settings
from lensdff.shared.errors import LensdffError, UnavailableError
from lensdff.shared.keys import SERVICES
from lensdff.shared.messages import DemoList, DemoListRequest, DemoSummary, Health
from tqdm import tqdm

QUICK_METHODS = ("sampler", "lensdff")
FULL_LAYOUTS = (0, 1, 2)


def needed_primitives() -> set[str]:
    return {t.primitive for scene in TEST_SCENES for t in scene.targets}


def usable_demos(client: Client, timeout_s: float = 60.0) -> tuple[list[DemoSummary], str | None]:
    """The stored demos recorded with the vision-language backend perception runs now
    (a retrained model has a new name: older demos live in another feature space), and
    that backend's name."""
    listed = client.request("distill", "demos/list", DemoListRequest(), timeout_s=timeout_s)
    perception = client.request("perception", "health", timeout_s=timeout_s)
    assert isinstance(listed, DemoList) and isinstance(perception, Health)
    backend = perception.backends.get("vision_language")
    return [d for d in listed.demos if d.backend == backend], backend


def ensure_demos(
    client: Client,
    *,
    full: bool,
    timeout_s: float = 120.0,
    failures: DemoFailures | None = None,
    retry_failed: bool = False,
    primitives: Collection[str] | None = None,
) -> list[str]:
    """Record the demos the benchmark needs that the store lacks; returns what was done.
    Quick (not `full`): one demo for each of `primitives` (default: those of the test
    scenes' targets).

    Specs whose search found no holding grasp before are skipped (`failures`, default
    `$LENSDFF_HOME/demo-failures.json`) unless `retry_failed`."""
    needed = set(primitives) if primitives is not None else needed_primitives()
    failures = failures if failures is not None else DemoFailures()
    if retry_failed:
        failures.clear()
    settings = RecordSettings(timeout_s=timeout_s)
    usable, backend = usable_demos(client, timeout_s)
    have = {(d.object_name, d.primitive, d.prompt) for d in usable}
    have_primitives: set[str] = {d.primitive for d in usable}
    wanted: list[tuple[DemoScene, DemoSpec]] = []
    notes = []
    remembered = 0
    for demo_scene, spec in demo_specs() if full else quick_first(demo_specs()):
        if (spec.object_name, spec.primitive, spec.prompt) in have:
            continue
        if not full and spec.primitive not in needed:
            continue
        if failure_key(spec, demo_scene.seed, str(backend), settings) in failures:
            remembered += 1
            continue
        wanted.append((demo_scene, spec))
    if remembered:
        notes.append(
            f"skipped {remembered} demo specs that found no holding grasp before "
            f"({failures.path}; --retry-demos tries them again)"
        )
    if not wanted:
        return [f"demo store holds {len(usable)} usable demos; nothing to record", *notes]
    # Quick: one demo per primitive is enough, so the bar counts primitives (a spec that
    # finds no grasp passes its primitive on to the next spec); full: every spec.
    lacking = needed - have_primitives
    bar = tqdm(total=len(wanted) if full else len(lacking), desc="recording demos", unit="demo")
    for scene_spec, spec in wanted:
        if not full and spec.primitive in have_primitives:
            continue
        scene = scene_of(client, scene_spec.seed, list(scene_spec.objects))
        try:
            summary = record_demo(
                client,
                scene,
                spec.object_name,
                spec.primitive,
                spec.prompt,
                settings=settings,
                progress=lambda text: bar.set_postfix_str(text),
            )
        except NoHoldingGraspError as error:
            notes.append(f"skipped {spec.object_name}/{spec.primitive}: {error.message}")
            failures.add(failure_key(spec, scene_spec.seed, str(backend), settings), error.message)
            if full:
                bar.update()
            continue
        have_primitives.add(spec.primitive)
        bar.update()
        notes.append(f"recorded {summary.demo_id}")
    bar.close()
    missing = needed_primitives() - have_primitives
    if missing:
        notes.append(f"no demo for {', '.join(sorted(missing))}: those targets will fail")
    return notes


def ensure_validation(client: Client, num_grasps: int = 10) -> str:
    """Validate the demos that "validated" retrieval can choose between and that have no
    tally yet (`lensdff tune demos` for just those); returns what was done."""
    demos, _ = usable_demos(client)
    wanted = needing_validation(demos)
    if not wanted:
        return "every demo with a choice of retrieval has a validation tally"
    tallies = run_validation(client, wanted, num_grasps, VALIDATION_LAYOUTS)
    store_tallies(client, tallies)
    return f"validated {len(tallies)} demos for retrieval (`lensdff tune demos` redoes all)"


def _progress_bar(total: int) -> tuple[tqdm, object]:
    bar = tqdm(total=total, desc="grasping", unit="target")

    def update(outcome: TargetOutcome) -> None:
        held = outcome.held_over.get("3", 0)
        bar.set_postfix_str(
            f"{outcome.target} [{outcome.method}] held {held}/{len(outcome.held_s)}"
            + (f" ({outcome.error[:40]})" if outcome.error else "")
        )
        bar.update()

    return bar, update


def benchmark(
    client: Client,
    methods: Sequence[str],
    layouts: Sequence[int],
    num_grasps: int,
    targets: Collection[str] | None = None,
) -> BenchmarkResult:
    # `targets` are names of test targets (`_targets_arg`), each in one scene.
    per_layout = len(targets) if targets is not None else sum(len(s.targets) for s in TEST_SCENES)
    bar, update = _progress_bar(len(layouts) * per_layout * len(methods))
    try:
        return run_benchmark(
            client,
            methods,
            layouts=layouts,
            num_grasps=num_grasps,
            progress=update,  # type: ignore[arg-type]
            targets=targets,
        )
    finally:
        bar.close()


def summary_line(result: BenchmarkResult) -> str:
    """`sampler_held3s=... none_held3s=... enhance_held3s=... lensdff_held3s=...`"""
    fields = [f"{m}_held3s={result.fraction(m, '3'):.3f}" for m in METHODS if m in result.methods()]
    if "lensdff" in result.methods():
        fields.append(f"lensdff_held0s={result.fraction('lensdff', '0'):.3f}")
    first = result.methods()[0] if result.methods() else None
    fields.append(f"grasps={result.grasps(first) if first else 0}")
    return " ".join(fields)


@contextmanager
def pipeline_client(args: argparse.Namespace, *, keep_stack: bool = False) -> Iterator[Client]:
    """A client of the stack a pipeline command works with. With a router named
    (`--connect` or `LENSDFF_ZENOH_CONNECT`): the services behind it, checked first and
    left running. Otherwise the local stack of `--run-dir` (started here if it is not
    running, and then stopped afterwards unless `keep_stack`)."""
    named = getattr(args, "zenoh_connect", None) or os.environ.get("LENSDFF_ZENOH_CONNECT")
    if named:
        settings = runtime_settings(args, connect_timeout_s=10.0)
        endpoints = ", ".join(settings.zenoh.connect)
        with Client.connect(settings) as client:
            for name in SERVICES:
                try:
                    client.request(name, "health", timeout_s=10.0)
                except LensdffError as error:
                    raise UnavailableError(
                        f"no {name} service answers through {endpoints} (prefix "
                        f"{settings.prefix!r}): {error}. Start the stack there, or unset "
                        "--connect / LENSDFF_ZENOH_CONNECT to run on a local stack"
                    ) from None
            print(f"using the stack behind {endpoints} (prefix {settings.prefix!r})", flush=True)
            yield client
        return
    stack, started_here = _stack_for(getattr(args, "run_dir", None) or default_run_dir())
    # One `try` owns the stack from before its first process starts: a SIGTERM or Ctrl-C
    # that lands anywhere after (even on the line that reports the stack up) stops it.
    up = False
    try:
        if started_here:
            _start(stack)
        up = True
        with stack.connect() as client:
            yield client
    finally:
        if started_here and (not up or not keep_stack):
            stack.down()


def _stack_for(run_dir: Path) -> tuple[LocalStack, bool]:
    """The running stack of `run_dir` (False), or a new one not yet started (True)."""
    existing = LocalStack.load(run_dir)
    if existing is not None and existing.processes:
        if all(p.alive() for p in existing.processes.values()):
            return existing, False
        # Part of an earlier stack died: stop the rest before starting a new one, or its
        # survivors would be forgotten (stack.json is rewritten) and could answer beside
        # the new stack's services under the same prefix.
        dead = sorted(name for name, p in existing.processes.items() if not p.alive())
        print(f"stopping what is left of the stack in {run_dir} ({', '.join(dead)} died)")
        existing.down()
    # The default port unless something else holds it (another stack): then any free one.
    stack = LocalStack(run_dir=run_dir)
    if port_in_use(stack.port):
        stack = LocalStack(run_dir=run_dir, port=free_port())
    return stack, True


def _start(stack: LocalStack) -> None:
    print(f"starting the local stack (router on {stack.endpoint} + 4 services) ...", flush=True)
    started = time.monotonic()
    stack.up(timeout_s=300.0)
    print(f"stack up in {time.monotonic() - started:.1f} s; logs in {stack.run_dir}", flush=True)


def layouts_arg(text: str) -> tuple[int, ...]:
    """`--layouts` of the benchmark: a count, a list or a range of test layouts."""
    return parse_layouts(text, MAX_LAYOUT)


def add_arguments(parser: argparse.ArgumentParser, *, main_job: bool) -> None:
    parser.add_argument("--out", type=Path, default=Path("report"), help="report folder")
    parser.add_argument("--run-dir", type=Path, default=None, help="default ~/.lensdff/stack")
    parser.add_argument("--grasps", type=int, default=10, help="grasps per target (paper: 10)")
    parser.add_argument(
        "--full",
        action="store_true",
        help="all methods, 3 layouts, all demos (validated for retrieval the first time)",
    )
    parser.add_argument(
        "--methods", default=None, help=f"comma-separated subset of {', '.join(ALL_METHODS)}"
    )
    parser.add_argument(
        "--layouts",
        type=layouts_arg,
        default=None,
        help="scene layouts: a count N (layouts 0..N-1), a list 3,4 or a range 3-7",
    )
    parser.add_argument(
        "--targets",
        default=None,
        help="comma-separated test targets to run (default all 12), e.g. 'dustpan,headphones'",
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the table here")
    parser.add_argument(
        "--no-pictures", action="store_true", help="skip the grasp and feature-field pictures"
    )
    parser.add_argument(
        "--retry-demos",
        action="store_true",
        help="search again the demo specs that found no holding grasp before",
    )
    if main_job:
        parser.add_argument(
            "--keep-stack", action="store_true", help="leave the stack running afterwards"
        )


def run(args: argparse.Namespace, *, main_job: bool) -> int:
    methods = (
        tuple(m.strip() for m in args.methods.split(",") if m.strip())
        if args.methods
        else (ALL_METHODS if args.full else METHODS if not main_job else QUICK_METHODS)
    )
    unknown = set(methods) - set(ALL_METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; choose from {', '.join(ALL_METHODS)}")
    targets = _targets_arg(getattr(args, "targets", None))
    layouts = args.layouts or (FULL_LAYOUTS if args.full else (0,))
    draw = "lensdff" in methods and not getattr(args, "no_pictures", False)
    fields: list[Path] = []
    pictures: list[Path] = []
    with pipeline_client(args, keep_stack=getattr(args, "keep_stack", False)) as client:
        for note in ensure_demos(client, full=args.full, retry_failed=args.retry_demos):
            print(note, flush=True)
        if args.full:
            print(ensure_validation(client), flush=True)
        result = benchmark(client, methods, layouts, args.grasps, targets)
        if draw:  # the pictures are asked of the services, so while the stack is up
            fields = field_pictures(client, result, args.out)
            pictures = grasp_pictures(client, result, args.out)
    report = write_report(result, args.out, pictures, fields, command=_command_line())
    if args.json is not None:
        result.write_json(args.json)
    print(success_table(result))
    print(f"report: {report}")
    print(summary_line(result))
    return 0


def _targets_arg(text: str | None) -> frozenset[str] | None:
    """`--targets`: names of test targets as docs/benchmark.md lists them (None: all)."""
    if text is None:
        return None
    names = frozenset(name.strip() for name in text.split(",") if name.strip())
    known = [t.object_name for s in TEST_SCENES for t in s.targets]
    if unknown := sorted(names - set(known)):
        raise ValueError(f"unknown test targets {unknown}; choose from {', '.join(known)}")
    if not names:
        raise ValueError(f"--targets names none; choose from {', '.join(known)}")
    return names


def _command_line() -> str:
    """How this process was started, as a user would type it, with the LENSDFF_*
    settings of its environment that change what runs (the planner's, the evaluator's,
    perception's and distill's; not where the state lives or how to reach the router)."""
    program = Path(sys.argv[0])
    head = ["lensdff"] if program.name == "lensdff" else ["python", str(program)]
    settings = [
        f"{name}={value}"
        for name, value in sorted(os.environ.items())
        if name.startswith("LENSDFF_") and name not in _NOT_REPRODUCED
    ]
    return shlex.join([*settings, *head, *sys.argv[1:]])


# Where a run keeps its state and how it reaches the services: not part of what it measured.
_NOT_REPRODUCED = frozenset(
    {"LENSDFF_HOME", "LENSDFF_DATA_DIR", "LENSDFF_ZENOH_CONNECT", "LENSDFF_PREFIX"}
)


def main(argv: Sequence[str] | None = None) -> int:
    """benchmarks/sim.py: the benchmark with every method by default."""
    parser = argparse.ArgumentParser(prog="benchmarks/sim.py", description=__doc__)
    add_arguments(parser, main_job=False)
    return run(parser.parse_args(argv), main_job=False)


if __name__ == "__main__":
    sys.exit(main())
