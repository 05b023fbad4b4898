"""The benchmark report: `results.md` and `index.html` (static, opens from disk) with the
success table beside the paper's, the findings, stage timings and every target's outcome;
a bar chart of the methods (PNG); per target, a picture of what perception segmented and
of the feature fields before and after alignment (`figures.py`) and one of the best grasp;
the machine it ran on and the command that reproduces it."""

from __future__ import annotations

import html
import os
import platform
import statistics
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path

from lensdff.app.bench import BUCKETS, BenchmarkResult


def picture_name(kind: str, scene_seed: int, target: str) -> str:
    """File name of a per-target picture (`kind`: "grasp" or "fields")."""
    return f"{kind}-{scene_seed}-{target.replace(' ', '_')}.png"


# The paper's simulation table (Isaac Sim, 120 grasps per method; design notes, section 3):
# held > 3 / 2 / 1 / 0 s, in %; ablations are published for > 3 s only (None: not given).
PAPER_ROWS: tuple[tuple[str, str, tuple[float | None, ...]], ...] = (
    ("sampler", "normal-based sampler only", (2.5, 2.5, 2.5, 7.5)),
    ("none", "no alignment", (0.0, None, None, None)),
    ("enhance", "+ language enhancement", (34.2, None, None, None)),
    (
        "lensdff",
        "LensDFF (+ test-time alignment; multi-view demo, single-view test; validated retrieval; "
        "collision penalty)",
        (40.8, 40.8, 41.7, 85.0),
    ),
    ("lensdff_single_view_demo", "single-view demo + single-view test", (30.0, None, None, None)),
    ("lensdff_multiview", "multi-view demo + multi-view test", (22.5, None, None, None)),
    (
        "lensdff_no_collision",
        "LensDFF without the collision penalty (as in the paper)",
        (40.8, 40.8, 41.7, 85.0),
    ),
    (
        "lensdff_language_retrieval",
        "LensDFF with the paper's demo retrieval (grasp feature vs prompt)",
        (40.8, 40.8, 41.7, 85.0),
    ),
)


def paper_table(result: BenchmarkResult) -> str:
    """This run's success beside the paper's, in the paper's row order."""
    header = ["method", "paper's name"]
    header += [f"held > {b} s" for b in BUCKETS] + [f"paper > {b} s" for b in BUCKETS]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    ran = set(result.methods())
    for method, name, paper in PAPER_ROWS:
        if method not in ran:
            continue
        ours = [f"{100 * result.fraction(method, b):.1f} %" for b in BUCKETS]
        theirs = ["" if v is None else f"{v:.1f} %" for v in paper]
        lines.append(f"| {method} | {name} | " + " | ".join(ours + theirs) + " |")
    return "\n".join(lines)


def machine_description() -> str:
    """The machine the run is on: OS, CPU count, memory, Python, torch and its device."""
    import psutil

    parts = [
        platform.platform(),
        f"{os.cpu_count()} CPUs",
        f"{psutil.virtual_memory().total / 2**30:.0f} GiB RAM",
        f"Python {platform.python_version()}",
    ]
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
        parts.append(f"torch {torch.__version__} ({gpu})")
    except ImportError:
        parts.append("no torch")
    return ", ".join(parts)


def success_table(result: BenchmarkResult) -> str:
    """Success per method; the last two columns: held > 3 s with the pre-grasp hand clear
    of the table and the other objects, and the grasps whose pre-grasp hand was not."""
    lines = [
        "| method | "
        + " | ".join(f"held > {b} s" for b in BUCKETS)
        + " | held > 3 s, clear | pre-grasp penetration | grasps |",
        "|---|" + "---|" * (len(BUCKETS) + 3),
    ]
    for method in result.methods():
        cells = []
        for bucket in BUCKETS:
            cell = f"{100 * result.fraction(method, bucket):.1f} %"
            by_layout = result.fraction_by_layout(method, bucket)
            if len(by_layout) > 1:
                cell += f" ± {100 * statistics.stdev(by_layout):.1f}"
            cells.append(cell)
        cells.append(f"{100 * result.fraction_clear(method):.1f} %")
        cells.append(f"{100 * result.fraction_penetrating(method):.1f} %")
        count = sum(1 for o in result.outcomes if o.method == method) * result.num_grasps
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {count} |")
    return "\n".join(lines)


def stage_table(result: BenchmarkResult) -> str:
    stages = sorted({s for m in result.methods() for s in result.stage_medians(m)})
    lines = [
        "| method | " + " | ".join(stages) + " |",
        "|---|" + "---|" * len(stages),
    ]
    for method in result.methods():
        medians = result.stage_medians(method)
        lines.append(
            f"| {method} | "
            + " | ".join(f"{medians[s]:.3f}" if s in medians else "" for s in stages)
            + " |"
        )
    return "\n".join(lines)


def target_table(result: BenchmarkResult) -> str:
    lines = [
        "| layout | scene | target | primitive | method | view | demo | held > 3 s | error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for o in result.outcomes:
        held = f"{o.held_over.get('3', 0)}/{len(o.held_s)}" if o.error is None else ""
        lines.append(
            f"| {o.layout} | {o.scene_seed} | {o.target} | {o.primitive} | {o.method} | "
            f"{'' if o.view_index is None else o.view_index} | {o.demo_id or ''} | {held} | "
            f"{(o.error or '').replace('|', '/')[:80]} |"
        )
    return "\n".join(lines)


def success_chart(result: BenchmarkResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = result.methods()
    fig, ax = plt.subplots(figsize=(8.6, 3.6), dpi=120)
    width = 0.8 / max(1, len(methods))
    for index, method in enumerate(methods):
        values = [100 * result.fraction(method, b) for b in BUCKETS]
        positions = [k + index * width for k in range(len(BUCKETS))]
        ax.bar(positions, values, width, label=method)
    ax.set_xticks([k + 0.4 - width / 2 for k in range(len(BUCKETS))])
    ax.set_xticklabels([f"held > {b} s" for b in BUCKETS])
    ax.set_ylabel("grasps (%)")
    ax.set_ylim(0, 100)
    ax.set_title(
        f"simulated grasp success, {result.grasps(methods[0]) if methods else 0} grasps per method"
    )
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the bars
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def target_chart(result: BenchmarkResult, path: Path) -> None:
    """Held > 3 s of each target, every method's bar beside the others'."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods, targets = result.methods(), result.targets()
    fig, ax = plt.subplots(figsize=(8.6, 1.2 + 0.32 * len(targets) * max(1, len(methods)) ** 0.5))
    height = 0.8 / max(1, len(methods))
    for index, method in enumerate(methods):
        fractions = result.fraction_by_target(method, "3")
        rows = [k for k, t in enumerate(targets) if t in fractions]
        values = [100 * fractions[targets[k]] for k in rows]
        ax.barh([k + index * height for k in rows], values, height, label=method)
    ax.set_yticks([k + 0.4 - height / 2 for k in range(len(targets))])
    ax.set_yticklabels(targets)
    ax.invert_yaxis()  # the first target on top, as in the tables
    ax.set_xlim(0, 100)
    ax.set_xlabel("held > 3 s (% of the target's grasps)")
    layouts = len(result.layouts)
    ax.set_title(
        f"each target over {layouts} layout{'s' if layouts != 1 else ''}, "
        f"{result.num_grasps * layouts} grasps per target and method"
    )
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# The paper's held > 3 s as fractions (from `PAPER_ROWS`) and this project's targets.
PAPER_HELD3S = {m: row[0] / 100 for m, _, row in PAPER_ROWS if row[0] is not None}
TARGET_LENSDFF_HELD3S = 0.60
TARGET_RATIO_VS_SAMPLER = 10.0


def findings(result: BenchmarkResult) -> list[str]:
    """Plain statements of where the figures stand against the targets and the paper."""
    held = {m: result.fraction(m, "3") for m in result.methods()}
    lines = []
    if "lensdff" in held:
        verdict = "meets" if held["lensdff"] >= TARGET_LENSDFF_HELD3S else "does NOT meet"
        lines.append(
            f"LensDFF held > 3 s: {100 * held['lensdff']:.1f} % ({verdict} the target of "
            f"{100 * TARGET_LENSDFF_HELD3S:.0f} %; paper {100 * PAPER_HELD3S['lensdff']:.1f} %)."
        )
        if "sampler" in held:
            ratio = held["lensdff"] / held["sampler"] if held["sampler"] else float("inf")
            verdict = "meets" if ratio >= TARGET_RATIO_VS_SAMPLER else "does NOT meet"
            lines.append(
                f"LensDFF / sampler: {ratio:.2f}x ({verdict} the target of "
                f"{TARGET_RATIO_VS_SAMPLER:.0f}x); the sampler alone holds "
                f"{100 * held['sampler']:.1f} % here against {100 * PAPER_HELD3S['sampler']:.1f} % "
                "in the paper."
            )
    ladder = [m for m in ("none", "enhance", "lensdff") if m in held]
    if len(ladder) == 3:
        head, unordered = _ablation(held, "Alignment ablation", ladder)
        lines.append(
            head
            + ("NOT strictly ordered as in the paper." if unordered else "ordered as in the paper.")
        )
    clear = {m: result.fraction_clear(m) for m in result.methods()}
    if "lensdff" in clear:
        lines.append(
            "Held > 3 s with the pre-grasp hand clear of the table and the other objects "
            "(what a robot could execute as planned; the paper's protocol does not check it): "
            + ", ".join(f"{m} {100 * clear[m]:.1f} %" for m in result.methods())
            + "."
        )
    # The paper's representation ablation: multi-view demo + single-view test (lensdff)
    # above single-view demo + single-view test, above multi-view demo + multi-view test.
    views = [m for m in ("lensdff_multiview", "lensdff_single_view_demo", "lensdff") if m in held]
    if len(views) == 3:
        head, unordered = _ablation(held, "Representation ablation", views)
        lines.append(
            head
            + (
                "NOT ordered as in the paper: "
                + "; ".join(
                    f"{low} {100 * held[low]:.1f} % is not below {high} {100 * held[high]:.1f} %"
                    for low, high in unordered
                )
                + "."
                if unordered
                else "ordered as in the paper."
            )
        )
    for extra in (
        "lensdff_multiview",
        "lensdff_single_view_demo",
        "lensdff_no_collision",
        "lensdff_language_retrieval",
    ):
        if extra in held and "lensdff" in held:
            lines.append(
                f"{extra}: {100 * held[extra]:.1f} % against lensdff {100 * held['lensdff']:.1f} %."
            )
    return lines


def _ablation(
    held: dict[str, float], title: str, steps: Sequence[str]
) -> tuple[str, list[tuple[str, str]]]:
    """`steps`, in the paper's rising order -> "<title> (figures; paper ... %): " and the
    neighbouring pairs that do not rise here."""
    figures = ", ".join(f"{m} {100 * held[m]:.1f} %" for m in steps)
    paper = " / ".join(f"{100 * PAPER_HELD3S[m]:g}" for m in steps)
    unordered = [(low, high) for low, high in pairwise(steps) if not held[low] < held[high]]
    return f"{title} ({figures}; paper {paper} %): ", unordered


def write_report(
    result: BenchmarkResult,
    out_dir: Path,
    pictures: list[Path] | None = None,
    field_pictures: list[Path] | None = None,
    command: str | None = None,
) -> Path:
    """Write `results.md`, `index.html`, `success.png`, `targets.png` and `benchmark.json`
    to `out_dir`; returns the path of `results.md`. `pictures` (best grasps) and
    `field_pictures` (feature fields) are PNGs in `out_dir` named by `picture_name`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    success_chart(result, out_dir / "success.png")
    target_chart(result, out_dir / "targets.png")
    result.write_json(out_dir / "benchmark.json")
    machine = machine_description()
    run_line = (
        f"Layouts: {result.layouts}; {result.num_grasps} grasps per target; "
        f"wall time {result.wall_s:.0f} s."
    )
    per_target = _per_target_pictures(result, pictures or [], field_pictures or [])
    parts = [
        "# LensDFF simulation benchmark",
        "",
        run_line,
        "",
        f"Machine: {machine}.",
        "",
        f"Reproduce: `{command}`" if command else "",
        "",
        "![success](success.png)",
        "",
        "## Findings",
        "",
        *[f"- {line}" for line in findings(result)],
        "",
        "## Against the paper (fraction of grasps held longer than each duration)",
        "",
        paper_table(result),
        "",
        "## Success with the spread over layouts",
        "",
        success_table(result),
        "",
        "## Median time per stage (s)",
        "",
        stage_table(result),
        "",
        "## Targets",
        "",
        "![each target](targets.png)",
        "",
        target_table(result),
    ]
    if per_target:
        parts += ["", "## Each target (lensdff, first layout)", ""]
        for title, images in per_target:
            parts += [f"### {title}", "", *[f"![{p.stem}]({p.name})" for p in images], ""]
    report = out_dir / "results.md"
    report.write_text("\n".join(parts) + "\n")
    _write_html(result, out_dir / "index.html", run_line, machine, command, per_target)
    return report


def _per_target_pictures(
    result: BenchmarkResult, pictures: list[Path], field_pictures: list[Path]
) -> list[tuple[str, list[Path]]]:
    """(title, [fields picture, grasp picture]) per target that has either, in run order."""
    by_name = {p.name: p for p in [*field_pictures, *pictures]}
    sections = []
    seen = set()
    for outcome in result.outcomes:
        key = (outcome.scene_seed, outcome.target)
        if key in seen:
            continue
        images = [
            by_name[name]
            for kind in ("fields", "grasp")
            if (name := picture_name(kind, *key)) in by_name
        ]
        if images:
            seen.add(key)
            sections.append((f"{outcome.target} (scene {outcome.scene_seed})", images))
    return sections


def _markdown_table_html(table: str) -> str:
    """One of this module's Markdown tables as an HTML table."""
    rows = [
        [html.escape(cell.strip()) for cell in line.strip().strip("|").split("|")]
        for line in table.splitlines()
        if not line.startswith("|---")
    ]
    head = "".join(f"<th>{cell}</th>" for cell in rows[0])
    body = "".join(
        "<tr>" + "".join(f"<td>{cell}</td>" for cell in row) + "</tr>" for row in rows[1:]
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


_STYLE = """
body { font-family: sans-serif; max-width: 1250px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.85em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; }
th { background: #eee; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.3em 0; }
code { background: #f4f4f4; padding: 0.1em 0.3em; }
"""


def _write_html(
    result: BenchmarkResult,
    path: Path,
    run_line: str,
    machine: str,
    command: str | None,
    per_target: list[tuple[str, list[Path]]],
) -> None:
    e = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>LensDFF simulation benchmark</title>",
        f"<style>{_STYLE}</style></head><body>",
        "<h1>LensDFF simulation benchmark</h1>",
        f"<p>{e(run_line)}</p>",
        f"<p>Machine: {e(machine)}.</p>",
        f"<p>Reproduce: <code>{e(command)}</code></p>" if command else "",
        '<img src="success.png" alt="success by method">',
        "<h2>Findings</h2><ul>",
        *[f"<li>{e(line)}</li>" for line in findings(result)],
        "</ul>",
        "<h2>Against the paper (fraction of grasps held longer than each duration)</h2>",
        _markdown_table_html(paper_table(result)),
        "<h2>Success with the spread over layouts</h2>",
        _markdown_table_html(success_table(result)),
        "<h2>Median time per stage (s)</h2>",
        _markdown_table_html(stage_table(result)),
    ]
    if per_target:
        parts.append("<h2>Each target (lensdff, first layout)</h2>")
        for title, images in per_target:
            parts.append(f"<h3>{e(title)}</h3>")
            parts += [f'<img src="{e(p.name)}" alt="{e(p.stem)}">' for p in images]
    parts += [
        "<h2>Targets</h2>",
        '<img src="targets.png" alt="success of each target by method">',
        _markdown_table_html(target_table(result)),
        "</body></html>",
    ]
    path.write_text("\n".join(p for p in parts if p) + "\n")
