"""The benchmark's bookkeeping: success fractions, the tau curve, the report files."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lensdff.app.bench import BenchmarkResult, TargetOutcome
from lensdff.app.main_job import summary_line
from lensdff.app.plan import DEMO_OBJECTS, TEST_OBJECTS, TEST_SCENES
from lensdff.app.report import write_report
from lensdff.app.tune import ValidationOutcome, best_tau, success_curve


def _outcome(method: str, layout: int, held: list[float], error: str | None = None):
    return TargetOutcome(
        method=method,
        layout=layout,
        scene_seed=2000,
        target="soup can",
        primitive="cylindrical",
        prompt="the soup can",
        held_s=held,
        held_over={b: sum(h > float(b) or (b == "3" and h >= 3.0) for h in held) for b in "0123"},
        error=error,
    )


def test_fractions_count_failed_requests_as_misses() -> None:
    result = BenchmarkResult(
        outcomes=[
            _outcome("lensdff", 0, [3.0, 3.0, 0.5, 0.0]),
            _outcome("lensdff", 0, [], error="not_found: no view"),
            _outcome("sampler", 0, [0.0, 0.0, 0.0, 3.0]),
            _outcome("sampler", 0, [0.0, 0.0, 0.0, 0.0]),
        ],
        layouts=[0],
        num_grasps=4,
        wall_s=1.0,
    )
    assert result.fraction("lensdff", "3") == pytest.approx(2 / 8)
    assert result.fraction("lensdff", "0") == pytest.approx(3 / 8)
    assert result.fraction("sampler", "3") == pytest.approx(1 / 8)
    line = summary_line(result)
    assert line.startswith("sampler_held3s=0.125 lensdff_held3s=0.250 lensdff_held0s=0.375")
    assert line.endswith("grasps=8")


def test_held_clear_counts_only_grasps_whose_pre_grasp_hand_was_clear(tmp_path: Path) -> None:
    # Two of four held; one of those two started inside the table.
    first = _outcome("lensdff", 0, [3.0, 3.0, 0.5, 0.0])
    first.penetrating = [True, False, True, False]
    first.held_clear = 1
    failed = _outcome("lensdff", 0, [], error="not_found: no view")
    result = BenchmarkResult(outcomes=[first, failed], layouts=[0], num_grasps=4, wall_s=1.0)
    assert result.fraction_clear("lensdff") == pytest.approx(1 / 8)  # the failed request: 0
    assert result.fraction_penetrating("lensdff") == pytest.approx(2 / 4)  # of evaluated
    text = write_report(result, tmp_path, command="lensdff benchmark").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| lensdff | 25.0 %"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[5:8] == ["12.5 %", "50.0 %", "8"]  # held clear, flagged, grasps
    summary = json.loads((tmp_path / "benchmark.json").read_text())["summary"]["lensdff"]
    assert summary["held_over_3s_clear"] == pytest.approx(0.125)
    assert summary["pregrasp_penetration"] == pytest.approx(0.5)


def test_each_targets_fraction_is_over_its_layouts_with_failed_requests_as_misses() -> None:
    plum = replace(_outcome("lensdff", 1, [3.0, 3.0]), target="plum")
    result = BenchmarkResult(
        outcomes=[
            _outcome("lensdff", 0, [3.0, 0.0]),
            replace(_outcome("lensdff", 0, [0.0, 0.0]), target="plum"),
            _outcome("lensdff", 1, [], error="not_found: no view"),
            plum,
            _outcome("sampler", 1, [3.0, 3.0]),
        ],
        layouts=[0, 1],
        num_grasps=2,
        wall_s=1.0,
    )
    assert result.targets() == ["soup can", "plum"]
    assert result.fraction_by_target("lensdff", "3") == {"soup can": 0.25, "plum": 0.5}
    assert result.fraction_by_target("sampler", "3") == {"soup can": 1.0}  # plum not run


def test_the_report_has_the_table_the_chart_and_the_json(tmp_path: Path) -> None:
    result = BenchmarkResult(
        outcomes=[_outcome("lensdff", 0, [3.0, 0.0]), _outcome("lensdff", 1, [3.0, 3.0])],
        layouts=[0, 1],
        num_grasps=2,
        wall_s=2.0,
    )
    report = write_report(result, tmp_path, command="lensdff benchmark --layouts 2")
    assert report.name == "results.md"
    text = report.read_text()
    assert "| lensdff | 75.0 % ± 35.4" in text
    # Beside the paper: this run's 75.0 % held > 3 s, then the paper's 40.8 %.
    paper_row = next(line for line in text.splitlines() if line.startswith("| lensdff | LensDFF"))
    cells = [c.strip() for c in paper_row.strip("|").split("|")]
    assert cells[2] == "75.0 %" and cells[6] == "40.8 %" and cells[9] == "85.0 %"
    assert "Machine: " in text and f"{os.cpu_count()} CPUs" in text
    assert "`lensdff benchmark --layouts 2`" in text
    page = (tmp_path / "index.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "<td>75.0 % ± 35.4</td>" in page
    assert 'src="success.png"' in page and "lensdff benchmark --layouts 2" in page
    assert (tmp_path / "success.png").stat().st_size > 1000
    assert 'src="targets.png"' in page and "![each target](targets.png)" in text
    assert (tmp_path / "targets.png").stat().st_size > 1000
    data = json.loads((tmp_path / "benchmark.json").read_text())
    assert data["summary"]["lensdff"]["by_layout_held_over_3s"] == [0.5, 1.0]


def test_tau_curve_takes_each_targets_branch_from_its_similarity() -> None:
    outcomes = [
        # s = 0.7: "own" for tau <= 0.7, else "fused"
        ValidationOutcome("mug", "pinch", 0.7, held_own=2, held_fused=6, grasps=10),
        # s = 0.3: "own" only for tau <= 0.3
        ValidationOutcome("apple", "tripod", 0.3, held_own=5, held_fused=1, grasps=10),
        ValidationOutcome("bowl", "pinch", None, 0, 0, 0, error="no demo"),
    ]
    curve = dict(success_curve(outcomes))
    assert curve[0.0] == pytest.approx((2 + 5) / 20)  # both own
    assert curve[0.5] == pytest.approx((2 + 1) / 20)  # mug own, apple fused
    assert curve[0.75] == pytest.approx((6 + 1) / 20)  # both fused
    # Ties (0.0 .. 0.3 and 0.75 .. 1.0 both give 35 %) go to the value nearest the current.
    assert best_tau(list(curve.items()), current=0.6) == 0.75
    assert best_tau(list(curve.items()), current=0.1) == 0.1


def test_benchmark_objects_are_disjoint_and_in_the_library() -> None:
    from lensdff.shared.sim.objects import default_library

    library = default_library()
    assert not DEMO_OBJECTS & TEST_OBJECTS
    assert len(TEST_OBJECTS) == 12 and len(TEST_SCENES) == 4
    for name in DEMO_OBJECTS | TEST_OBJECTS:
        assert name in library


class RenderingClient:
    """Serves the evaluator's `render` verb in process, with the evaluator's renderer."""

    def request(self, service: str, verb: str, message: Any, timeout_s: float = 10.0) -> Any:
        from lensdff.evaluator.render import render_grasp
        from lensdff.shared.messages import RenderReply

        assert (service, verb) == ("evaluator", "render")
        rgb = render_grasp(
            message.scene, message.target, message.grasp, message.width, message.height
        )
        return RenderReply(rgb=rgb)


def test_grasp_pictures_are_written_for_the_best_grasps(tmp_path: Path) -> None:
    from lensdff.app.figures import grasp_pictures
    from lensdff.evaluator.render import example_wrap
    from lensdff.shared.sim.scene import make_scene

    scene = make_scene(3, ["soup can"], n_objects=1)
    outcome = _outcome("lensdff", 0, [3.0])
    outcome.scene_seed = scene.seed
    grasp = example_wrap(scene, "soup can").model_dump(mode="python")
    outcome.best_grasp = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in grasp.items()}
    json.dumps(outcome.best_grasp)  # what benchmark.json stores must be JSON
    result = BenchmarkResult([outcome], [0], 1, 1.0, scenes={scene.seed: scene})
    (picture,) = grasp_pictures(RenderingClient(), result, tmp_path)  # type: ignore[arg-type]
    assert picture.exists() and picture.stat().st_size > 5000
    assert "grasp-3-soup_can" in write_report(result, tmp_path, [picture]).read_text()
    assert 'src="grasp-3-soup_can.png"' in (tmp_path / "index.html").read_text()


def test_grasp_pictures_show_the_first_layout_of_a_run_without_layout_0(tmp_path: Path) -> None:
    # `--layouts 300-302` has no layout 0: the pictures are of layout 300, not absent.
    from lensdff.app.figures import grasp_pictures
    from lensdff.evaluator.render import example_wrap
    from lensdff.shared.sim.scene import make_scene

    scenes = {seed: make_scene(seed, ["soup can"], n_objects=1) for seed in (5, 6)}
    outcomes = []
    for layout, seed in zip((300, 301), scenes, strict=True):
        outcome = _outcome("lensdff", layout, [3.0])
        outcome.scene_seed = seed
        grasp = example_wrap(scenes[seed], "soup can").model_dump(mode="python")
        outcome.best_grasp = {
            k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in grasp.items()
        }
        outcomes.append(outcome)
    result = BenchmarkResult(outcomes, [300, 301], 1, 1.0, scenes=scenes)
    assert result.picture_layout == 300
    (picture,) = grasp_pictures(RenderingClient(), result, tmp_path)  # type: ignore[arg-type]
    assert picture.name == "grasp-5-soup_can.png"


def test_findings_say_plainly_what_is_not_met() -> None:
    from lensdff.app.report import findings

    result = BenchmarkResult(
        outcomes=[
            _outcome("sampler", 0, [3.0, 0.0, 0.0, 0.0]),
            _outcome("none", 0, [0.0, 0.0, 0.0, 0.0]),
            _outcome("enhance", 0, [0.0, 0.0, 0.0, 0.0]),
            _outcome("lensdff", 0, [3.0, 3.0, 0.0, 0.0]),
        ],
        layouts=[0],
        num_grasps=4,
        wall_s=1.0,
    )
    text = "\n".join(findings(result))
    assert "50.0 % (does NOT meet the target of 60 %" in text
    assert "2.00x (does NOT meet the target of 10x)" in text
    assert "NOT strictly ordered" in text


def test_findings_judge_the_representation_ablation() -> None:
    from lensdff.app.report import findings

    def result(multiview: list[float], single: list[float]) -> BenchmarkResult:
        return BenchmarkResult(
            outcomes=[
                _outcome("lensdff", 0, [3.0, 3.0, 0.0, 0.0]),
                _outcome("lensdff_multiview", 0, multiview),
                _outcome("lensdff_single_view_demo", 0, single),
            ],
            layouts=[0],
            num_grasps=4,
            wall_s=1.0,
        )

    ordered = "\n".join(findings(result([0.0] * 4, [3.0, 0.0, 0.0, 0.0])))
    assert "Representation ablation (lensdff_multiview 0.0 %" in ordered
    assert "paper 22.5 / 30 / 40.8 %): ordered as in the paper." in ordered
    reversed_ = "\n".join(findings(result([3.0, 3.0, 3.0, 0.0], [3.0, 0.0, 0.0, 0.0])))
    assert (  # only the step that fails is named
        "NOT ordered as in the paper: lensdff_multiview 75.0 % is not below "
        "lensdff_single_view_demo 25.0 %." in reversed_
    )


def test_figure_helpers_project_and_colour_consistently() -> None:
    from lensdff.app.figures import project, shared_pca_colours

    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    T_world_camera = np.eye(4)
    T_world_camera[:3, 3] = [0.1, -0.2, 0.5]
    points = np.array([[0.1, -0.2, 1.5], [0.2, -0.2, 1.5]])  # on the axis, then 0.1 m right
    np.testing.assert_allclose(project(points, K, T_world_camera), [[320, 240], [380, 240]])
    rng = np.random.default_rng(0)
    test, demo = rng.normal(size=(50, 8)), rng.normal(size=(30, 8))
    demo[:5] = test[:5]  # the same features must get the same colour on both sides
    test_rgb, demo_rgb = shared_pca_colours(test, demo)
    assert test_rgb.shape == (50, 3) and demo_rgb.shape == (30, 3)
    assert test_rgb.min() >= 0 and test_rgb.max() <= 1
    np.testing.assert_allclose(test_rgb[:5], demo_rgb[:5])


def test_the_reproduce_line_carries_the_settings_that_change_the_run(monkeypatch) -> None:
    from lensdff.app.main_job import _command_line

    monkeypatch.setattr("sys.argv", ["/venv/bin/lensdff", "benchmark", "--layouts", "3-5"])
    monkeypatch.setenv("LENSDFF_PLANNER_ITERATIONS", "5")
    monkeypatch.setenv("LENSDFF_HOME", "/tmp/somewhere")
    monkeypatch.setenv("LENSDFF_ZENOH_CONNECT", "tcp/10.0.0.2:7447")
    line = _command_line()
    assert line.startswith("LENSDFF_PLANNER_ITERATIONS=5 ")
    assert line.endswith("lensdff benchmark --layouts 3-5")
    assert "LENSDFF_HOME" not in line and "LENSDFF_ZENOH_CONNECT" not in line
