"""Several instances of a service in the local stack: names, commands, the state file
(the live behaviour: tests/integration/test_instances_live.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from lensdff.app.stack import LocalStack, StackProcess, _command, instance_names, service_of


def test_each_instance_is_a_process_of_its_own_name_running_its_service() -> None:
    assert instance_names("evaluator", 1) == ["evaluator"]
    assert instance_names("planner", 3) == ["planner", "planner-2", "planner-3"]
    assert service_of("planner-3") == "planner" and service_of("evaluator") == "evaluator"
    assert service_of("router") == "router" and service_of("nothing-2") == "nothing-2"
    assert _command("evaluator-2", "tcp/127.0.0.1:1")[-1] == "lensdff.evaluator.service"
    with pytest.raises(ValueError, match="at least one instance"):
        instance_names("planner", 0)


def test_a_stack_starts_every_instance_and_records_them(tmp_path: Path) -> None:
    stack = LocalStack(
        run_dir=tmp_path, services=("evaluator", "planner"), instances={"evaluator": 2}
    )
    assert stack.service_names() == ["evaluator", "evaluator-2", "planner"]
    assert stack._processes_of(["evaluator"]) == ["evaluator", "evaluator-2"]
    assert stack._processes_of(["evaluator-2", "planner"]) == ["evaluator-2", "planner"]
    stack.processes["evaluator-2"] = StackProcess("evaluator-2", 1, 0.0, "evaluator-2.log")
    stack.save()
    loaded = LocalStack.load(tmp_path)
    assert loaded is not None and loaded.instances == {"evaluator": 2}
    assert loaded.service_names() == stack.service_names()
    assert loaded.processes["evaluator-2"].log_path == "evaluator-2.log"
    with pytest.raises(ValueError, match="does not run"):
        LocalStack(run_dir=tmp_path, services=("planner",), instances={"evaluator": 2})
    with pytest.raises(ValueError, match="at least one"):
        LocalStack(run_dir=tmp_path, instances={"planner": 0})
