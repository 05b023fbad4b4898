"""Demo specs that found no holding grasp are remembered and skipped (`failures.py`)."""

from pathlib import Path
from typing import Any

import pytest
from lensdff.app import main_job
from lensdff.app.failures import DemoFailures, failure_key
from lensdff.app.plan import DemoSpec, demo_specs
from lensdff.app.record import NoHoldingGraspError, RecordSettings
from lensdff.shared.messages import DemoList, DemoSummary, Health

SPEC = DemoSpec("hammer", "hook", "the handle of a hammer")


def test_a_failure_survives_a_reload_and_clear_forgets_it(tmp_path: Path) -> None:
    path = tmp_path / "home" / "demo-failures.json"
    key = failure_key(SPEC, 1002, "embedded-minilm-v1@abc", RecordSettings())
    failures = DemoFailures(path)
    assert key not in failures
    failures.add(key, "no sampled hook grasp of hammer held for 3 s in 96 trials")
    reloaded = DemoFailures(path)
    assert key in reloaded and "96 trials" in (reloaded.why(key) or "")
    reloaded.clear()
    assert len(DemoFailures(path)) == 0
    assert not list(path.parent.glob(".demo-failures-*"))  # no temporary left behind


def test_the_key_changes_with_what_decides_the_search() -> None:
    base = failure_key(SPEC, 1002, "embedded-minilm-v1@abc", RecordSettings())
    assert failure_key(SPEC, 1003, "embedded-minilm-v1@abc", RecordSettings()) != base
    assert failure_key(SPEC, 1002, "clip@def", RecordSettings()) != base
    assert failure_key(SPEC, 1002, "embedded-minilm-v1@abc", RecordSettings(max_rounds=9)) != base
    assert failure_key(SPEC, 1002, "embedded-minilm-v1@abc", RecordSettings()) == base


@pytest.mark.parametrize("content", ["{not json", '["a list"]', '{"key": 3}'])
def test_an_unreadable_file_means_nothing_failed(tmp_path: Path, content: str) -> None:
    path = tmp_path / "demo-failures.json"
    path.write_text(content)
    assert len(DemoFailures(path)) == 0


class FakeClient:
    """Answers the two calls `ensure_demos` makes before recording."""

    def __init__(self, demos: list[DemoSummary] | None = None) -> None:
        self.demos = demos or []

    def request(self, service: str, verb: str, *_: Any, **__: Any) -> Any:
        if (service, verb) == ("distill", "demos/list"):
            return DemoList(demos=self.demos)
        assert (service, verb) == ("perception", "health")
        return Health(
            service="perception",
            instance_id="x",
            version="0",
            status="ok",
            uptime_s=1.0,
            pid=1,
            prefix="lensdff",
            verbs=[],
            backends={"vision_language": "embedded-minilm-v1@abc"},
            workers=1,
            queue_depth=0,
            queue_capacity=1,
        )


def test_ensure_demos_skips_remembered_failures_until_retried(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tried: list[tuple[str, str, str]] = []

    def never_holds(_client: Any, _scene: Any, obj: str, primitive: str, prompt: str, **_: Any):
        tried.append((obj, primitive, prompt))
        raise NoHoldingGraspError(f"no sampled {primitive} grasp of {obj} held")

    monkeypatch.setattr(main_job, "record_demo", never_holds)
    monkeypatch.setattr(main_job, "scene_of", lambda *_args, **_kwargs: None)
    failures = DemoFailures(tmp_path / "demo-failures.json")
    client = FakeClient()

    main_job.ensure_demos(client, full=True, failures=failures)  # type: ignore[arg-type]
    every_spec = len(demo_specs())
    assert len(tried) == every_spec and len(failures) == every_spec

    tried.clear()
    notes = main_job.ensure_demos(client, full=True, failures=failures)  # type: ignore[arg-type]
    assert tried == []
    assert any(f"skipped {every_spec} demo specs" in note for note in notes)

    main_job.ensure_demos(client, full=True, failures=failures, retry_failed=True)  # type: ignore[arg-type]
    assert len(tried) == every_spec


def test_only_demos_of_the_running_backend_are_usable() -> None:
    def demo(demo_id: str, backend: str) -> DemoSummary:
        return DemoSummary(
            demo_id=demo_id,
            object_name="mug",
            prompt="a mug",
            primitive="cylindrical",
            backend=backend,
            feature_dim=384,
            created_s=0.0,
        )

    client = FakeClient(
        [demo("old", "embedded-minilm-v1@0ld"), demo("now", "embedded-minilm-v1@abc")]
    )
    usable, backend = main_job.usable_demos(client)  # type: ignore[arg-type]
    assert backend == "embedded-minilm-v1@abc"
    assert [d.demo_id for d in usable] == ["now"]
