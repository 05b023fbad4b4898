"""`lensdff benchmark --targets`: a subset of the test targets, in their full scenes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from lensdff.app import bench
from lensdff.app.bench import TargetOutcome
from lensdff.app.main_job import _targets_arg
from lensdff.app.plan import TEST_SCENES
from lensdff.shared import messages as m


class _Evaluator:
    """Answers `observe` with no views; records which targets were observed."""

    def __init__(self) -> None:
        self.observed: list[str] = []

    def request(self, service: str, verb: str, request: object, **_: object) -> object:
        assert (service, verb) == ("evaluator", "observe")
        assert isinstance(request, m.ObserveRequest)
        self.observed.append(request.target)
        return m.ObserveReply(observations=[])


def test_only_the_named_targets_run_in_scenes_that_hold_all_their_objects(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    built: list[list[str]] = []

    def scene_of(client: object, seed: int, objects: list[str]) -> m.Scene:
        built.append(objects)
        return m.Scene(scene_id=f"test-{seed}", seed=seed, table_height_m=0.0, objects=[])

    def run_target(client, scene, target, method, views, **kwargs) -> TargetOutcome:  # type: ignore[no-untyped-def]
        return TargetOutcome(method, kwargs["layout"], 0, target.object_name, "", "")

    monkeypatch.setattr(bench, "scene_of", scene_of)
    monkeypatch.setattr(bench, "run_target", run_target)
    client = _Evaluator()
    result = bench.run_benchmark(
        client,  # type: ignore[arg-type]
        ("sampler", "lensdff"),
        layouts=(0, 1),
        targets={"dustpan", "plum"},
    )
    assert client.observed == ["plum", "dustpan"] * 2  # scene order, each layout
    assert [o.target for o in result.outcomes] == ["plum", "plum", "dustpan", "dustpan"] * 2
    assert built == [s.objects for s in TEST_SCENES] * 2  # every scene, all its objects


def test_target_names_are_checked_against_the_test_targets() -> None:
    assert _targets_arg(None) is None
    assert _targets_arg("dustpan, soup can") == {"dustpan", "soup can"}
    with pytest.raises(ValueError, match=r"unknown test targets \['spoon'\]; choose from soup can"):
        _targets_arg("dustpan,spoon")
    with pytest.raises(ValueError, match="names none"):
        _targets_arg(" , ")


def test_an_unknown_target_is_refused_before_any_stack_starts(tmp_path: Path) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "lensdff.app.cli", "benchmark", "--targets", "spoon"]
        + ["--run-dir", str(tmp_path / "stack")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2, run.stderr
    assert "error: unknown test targets ['spoon']; choose from soup can" in run.stderr
    assert not (tmp_path / "stack").exists()
