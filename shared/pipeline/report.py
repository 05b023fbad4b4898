"""The benchmark report: a Markdown file with the success table, per-target outcomes and
stage timings, and a bar chart of the success table (PNG)."""

from __future__ import annotations

import statistics
from pathlib import Path

import numpy as np
from lensdff.shared.pipeline.bench import BUCKETS, BenchmarkResult


def success_table(result: BenchmarkResult) -> str:
    lines = [
        "| method | " + " | ".join(f"held > {b} s" for b in BUCKETS) + " | grasps |",
        "|---|" + "---|" * (len(BUCKETS) + 1),
    ]
    for method in result.methods():
        cells = []
        for bucket in BUCKETS:
            cell = f"{100 * result.fraction(method, bucket):.1f} %"
            by_layout = result.fraction_by_layout(method, bucket)
            if len(by_layout) > 1:
                cell += f" ± {100 * statistics.stdev(by_layout):.1f}"
            cells.append(cell)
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
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=120)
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
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def grasp_pictures(
    result: BenchmarkResult, out_dir: Path, method: str = "lensdff", layout: int = 0
) -> list[Path]:
    """A picture of each target's best grasp of `method` (fingers closed, PyBullet)."""
    from lensdff.evaluator.render import render_grasp_png
    from lensdff.shared.messages import Grasp
    from tqdm import tqdm

    chosen = [
        o
        for o in result.outcomes
        if o.method == method
        and o.layout == layout
        and o.best_grasp
        and o.scene_seed in result.scenes
    ]
    paths = []
    for outcome in tqdm(chosen, desc="grasp pictures", unit="picture"):
        fields = dict(outcome.best_grasp)  # type: ignore[arg-type]
        for name in ("T_world_palm", "joints_pre_rad", "joints_target_rad"):
            fields[name] = np.asarray(fields[name], dtype=np.float64)
        grasp = Grasp.model_validate(fields)
        name = f"grasp-{outcome.scene_seed}-{outcome.target.replace(' ', '_')}.png"
        scene = result.scenes[outcome.scene_seed]
        paths.append(render_grasp_png(scene, outcome.target, grasp, out_dir / name, 480, 360))
    return paths


# The paper's simulation figures (held > 3 s) and this project's targets (issue tracker).
PAPER_HELD3S = {"sampler": 0.025, "none": 0.0, "enhance": 0.342, "lensdff": 0.408}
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
        ordered = held["none"] < held["enhance"] < held["lensdff"]
        figures = ", ".join(f"{m} {100 * held[m]:.1f} %" for m in ladder)
        lines.append(
            f"Alignment ablation ({figures}; paper 0 / 34.2 / 40.8 %): "
            + ("ordered as in the paper." if ordered else "NOT strictly ordered as in the paper.")
        )
    for extra in ("lensdff_multiview", "lensdff_single_view_demo", "lensdff_collision"):
        if extra in held and "lensdff" in held:
            lines.append(
                f"{extra}: {100 * held[extra]:.1f} % against lensdff {100 * held['lensdff']:.1f} %."
            )
    return lines


def write_report(
    result: BenchmarkResult, out_dir: Path, pictures: list[Path] | None = None
) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    chart = out_dir / "success.png"
    success_chart(result, chart)
    result.write_json(out_dir / "benchmark.json")
    parts = [
        "# LensDFF simulation benchmark",
        "",
        f"Layouts: {result.layouts}; {result.num_grasps} grasps per target; "
        f"wall time {result.wall_s:.0f} s.",
        "",
        "![success](success.png)",
        "",
        "## Findings",
        "",
        *[f"- {line}" for line in findings(result)],
        "",
        "## Success (fraction of grasps held longer than each duration)",
        "",
        success_table(result),
        "",
        "## Median time per stage (s)",
        "",
        stage_table(result),
        "",
        "## Targets",
        "",
        target_table(result),
    ]
    if pictures:
        parts += ["", "## Best grasp of each target (lowest energy, fingers closed)", ""]
        parts += [f"![{p.stem}]({p.name})" for p in pictures]
    report = out_dir / "report.md"
    report.write_text("\n".join(parts) + "\n")
    return report
