"""Bounded work without a stack: the request deadline API, the cost caps of
`shared/verbs.py` (and their table in docs/wire-format.md), the `ping` delay cap."""

from __future__ import annotations

import inspect
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from lensdff.shared import deadline, verbs
from lensdff.shared import messages as m
from lensdff.shared.config import RuntimeSettings, runtime_settings
from lensdff.shared.errors import BadRequestError, RequestTimeoutError
from lensdff.shared.keys import SERVICES
from lensdff.shared.runtime import Service

ROOT = Path(__file__).resolve().parents[2]


# ---- lensdff.shared.deadline --------------------------------------------------------------
def test_no_deadline_outside_a_request() -> None:
    assert deadline.current() is None and deadline.remaining_s() is None
    assert not deadline.expired()
    deadline.check_deadline("anything")  # a no-op: library code may call it anywhere


def test_check_deadline_raises_the_typed_timeout_once_the_deadline_passed() -> None:
    with deadline.within(time.monotonic() + 0.05):
        remaining = deadline.remaining_s()
        assert remaining is not None and 0 < remaining <= 0.05
        deadline.check_deadline()  # not yet
        time.sleep(0.06)
        assert deadline.expired()
        with pytest.raises(RequestTimeoutError, match="past its deadline .* after 3 of 9"):
            deadline.check_deadline("after 3 of 9 steps")
    assert deadline.current() is None  # the scope is reset on leaving


def test_scopes_nest_and_do_not_leak_into_other_threads() -> None:
    outer, inner = time.monotonic() + 100, time.monotonic() + 50
    seen: list[float | None] = []
    with deadline.within(outer):
        with deadline.within(inner):
            assert deadline.current() == inner
            thread = threading.Thread(target=lambda: seen.append(deadline.current()))
            thread.start()
            thread.join()
        assert deadline.current() == outer
    assert seen == [None]  # a thread a handler starts gets no deadline: pass current()


# ---- cost caps ------------------------------------------------------------------------------
def _observation(height: int, width: int) -> m.Observation:
    return m.Observation.model_construct(
        rgb=np.zeros((height, width, 3), np.uint8), depth_m=np.zeros((height, width), np.float32)
    )


def test_evaluate_is_capped_in_trials_and_the_refusal_names_the_limit() -> None:
    evaluate = verbs.contract("evaluator", "evaluate")
    grasp = m.Grasp.model_construct()
    at_cap = m.EvaluateRequest.model_construct(grasps=[grasp] * verbs.MAX_EVALUATE_TRIALS)
    verbs.check_cost("evaluator", evaluate, at_cap)
    over = m.EvaluateRequest.model_construct(grasps=[grasp] * (verbs.MAX_EVALUATE_TRIALS + 1))
    with pytest.raises(BadRequestError) as raised:
        verbs.check_cost("evaluator", evaluate, over)
    assert "257 trials (grasps x 1 trial per grasp)" in raised.value.message
    assert "limit of 256 trials per request (MAX_EVALUATE_TRIALS)" in raised.value.message
    assert raised.value.details == {"unit": "trials", "cost": 257, "limit": 256}


def test_observe_perceive_and_grasp_are_capped_in_pixels() -> None:
    observe = verbs.contract("evaluator", "observe")
    fine = m.ObserveRequest.model_construct(view_set="test", width=640, height=480)
    verbs.check_cost("evaluator", observe, fine)
    # Four demo views at 1920 x 1080: each view is allowed, together they are too many.
    big = m.ObserveRequest.model_construct(view_set="demo", width=1920, height=1080)
    with pytest.raises(BadRequestError, match=r"8,294,400 pixels \(views x width x height\)"):
        verbs.check_cost("evaluator", observe, big)

    perceive = verbs.contract("perception", "perceive")
    verbs.check_cost(
        "perception",
        perceive,
        m.PerceiveRequest.model_construct(observation=_observation(1080, 1920)),
    )
    with pytest.raises(BadRequestError, match="MAX_PERCEIVE_PIXELS"):
        verbs.check_cost(
            "perception",
            perceive,
            m.PerceiveRequest.model_construct(observation=_observation(1081, 1920)),
        )

    grasp = verbs.contract("planner", "grasp")
    six = [_observation(480, 640)] * 6  # the test view set at the default size
    verbs.check_cost(
        "planner", grasp, m.GraspRequest.model_construct(observations=six, num_grasps=10)
    )
    nine = [_observation(720, 1280)] * 9
    with pytest.raises(BadRequestError, match="observations x width x height.*MAX_VIEW_PIXELS"):
        verbs.check_cost(
            "planner", grasp, m.GraspRequest.model_construct(observations=nine, num_grasps=10)
        )
    with pytest.raises(BadRequestError, match="65 grasps .*MAX_GRASPS_PER_REQUEST"):
        verbs.check_cost(
            "planner", grasp, m.GraspRequest.model_construct(observations=six, num_grasps=65)
        )


def test_observe_view_counts_are_the_simulators() -> None:
    from lensdff.shared.sim.camera import demo_views
    from lensdff.shared.sim.config import VIEWS

    assert verbs.OBSERVE_VIEWS["demo"] == inspect.signature(demo_views).parameters["n"].default
    assert verbs.OBSERVE_VIEWS["test"] == len(VIEWS.test_views_deg)


def test_every_verb_has_a_positive_default_deadline() -> None:
    for service in SERVICES:
        for contract in verbs.contracts(service).values():
            assert contract.default_timeout_s > 0, (service, contract.name)


def test_the_wire_format_doc_lists_the_caps_of_verbs_py() -> None:
    """docs/wire-format.md's cost-cap table is the constants', not a copy that drifts."""
    text = (ROOT / "docs" / "wire-format.md").read_text()
    section = text.split("## Cost caps", 1)[1].split("\n## ", 1)[0]
    documented = {
        name: int(value.replace(",", ""))
        for name, value in re.findall(r"`(MAX_[A-Z_]+)` \| ([\d,]+)", section)
    }
    constants = {
        name: getattr(verbs, name)
        for name in dir(verbs)
        if name.startswith("MAX_") and isinstance(getattr(verbs, name), int)
    }
    assert documented == constants
    assert f"{verbs.PING_DELAY_CAP_S:g} s" in section
    assert f"every other verb | {verbs.DEFAULT_TIMEOUT_S:g} s" in section
    for service in SERVICES:
        for contract in verbs.contracts(service).values():
            if not contract.inline and contract.default_timeout_s != verbs.DEFAULT_TIMEOUT_S:
                row = f"`{contract.name}` | {contract.default_timeout_s:g} s"
                assert row in section, contract.name


# ---- the ping delay cap ---------------------------------------------------------------------
class _Planner(Service):
    name = "planner"  # a service name the verb table knows; never run here


def test_ping_delay_is_capped_unless_the_debug_setting_allows_more() -> None:
    plain = _Planner(RuntimeSettings())
    with pytest.raises(BadRequestError, match="over this service's limit of 1 s.*DEBUG_PING"):
        plain._ping(m.PingRequest(delay_s=1.5))
    started = time.monotonic()
    assert isinstance(plain._ping(m.PingRequest(delay_s=0.05)), m.PingReply)
    assert time.monotonic() - started >= 0.05
    debug = _Planner(runtime_settings(env={"LENSDFF_DEBUG_PING_DELAY_S": "5"}))
    assert debug.settings.debug_ping_delay_s == 5.0
    with deadline.within(time.monotonic() + 0.2):  # a long delay still ends at the deadline
        started = time.monotonic()
        with pytest.raises(RequestTimeoutError, match="during its delay"):
            debug._ping(m.PingRequest(delay_s=3))
        assert 0.19 <= time.monotonic() - started < 0.5
    with pytest.raises(BadRequestError, match="limit of 5 s"):
        debug._ping(m.PingRequest(delay_s=6))
