"""`lensdff tune demos`: which demos are tried where, and the --layouts argument."""

from __future__ import annotations

import argparse

import pytest
from lensdff.app.plan import DEMO_SCENES, TEST_SCENE_SEED, demo_specs
from lensdff.app.validation import (
    LAYOUT_SEED_STEP,
    MAX_VALIDATION_LAYOUT,
    jobs_for,
    needing_validation,
    validation_layouts_arg,
)
from lensdff.shared import messages as m


def _demo(demo_id: str, object_name: str, primitive: str, grasps: int | None = None):
    return m.DemoSummary(
        demo_id=demo_id,
        object_name=object_name,
        prompt=f"a {object_name}",
        primitive=primitive,
        backend="b",
        feature_dim=4,
        created_s=0.0,
        validation_held=None if grasps is None else 0,
        validation_grasps=grasps,
    )


def test_a_demo_is_tried_on_every_spec_of_its_primitive_but_its_own_object():
    mug = _demo("mug-hook", "mug", "hook")
    pitcher = _demo("pitcher-hook", "pitcher", "hook")
    jobs = jobs_for([mug, pitcher], layouts=(0, 2), min_grasps=0)
    hook_specs = [(s, spec) for s, spec in demo_specs() if spec.primitive == "hook"]
    assert len(jobs) == 2 * len(hook_specs)
    for job in jobs:
        assert job.spec.primitive == "hook" and job.layout in (0, 2)
        assert all(d.object_name != job.spec.object_name for d in job.demos)
    on_hammer = [j for j in jobs if j.spec.object_name == "hammer"]
    assert on_hammer and all(
        [d.demo_id for d in j.demos] == ["mug-hook", "pitcher-hook"] for j in on_hammer
    )
    with pytest.raises(ValueError, match="validation layout"):
        jobs_for([mug], layouts=(MAX_VALIDATION_LAYOUT + 1,))


def test_a_demo_with_few_targets_gets_more_layouts_until_it_has_the_minimum_grasps():
    from lensdff.app.validation import demo_layouts

    mug_hook = _demo("mug-hook", "mug", "hook")  # 2 other hook specs: 20 grasps a layout
    water_pinch = _demo("water-bottle-pinch", "water bottle", "pinch")  # 8: 80 a layout
    assert demo_layouts(mug_hook, (0, 1), num_grasps=10, min_grasps=100) == (0, 1, 2, 3, 4)
    assert demo_layouts(mug_hook, (0, 3), num_grasps=10, min_grasps=60) == (0, 3, 4)
    assert demo_layouts(water_pinch, (0, 1), num_grasps=10, min_grasps=100) == (0, 1)
    assert demo_layouts(mug_hook, (0,), num_grasps=10, min_grasps=10**6)[-1] == (
        MAX_VALIDATION_LAYOUT
    )
    jobs = jobs_for([mug_hook, water_pinch], layouts=(0, 1), num_grasps=10, min_grasps=100)
    grasps = {
        demo.demo_id: 10 * sum(demo in job.demos for job in jobs)
        for demo in (mug_hook, water_pinch)
    }
    assert grasps == {"mug-hook": 100, "water-bottle-pinch": 160}
    assert {job.layout for job in jobs if water_pinch in job.demos} == {0, 1}


def test_validation_layouts_stay_below_the_test_scene_seeds():
    highest = max(s.seed for s in DEMO_SCENES) + LAYOUT_SEED_STEP * MAX_VALIDATION_LAYOUT
    assert highest < TEST_SCENE_SEED
    assert highest + LAYOUT_SEED_STEP >= TEST_SCENE_SEED


def test_only_unvalidated_demos_with_a_choice_need_validation():
    demos = [
        _demo("a", "mug", "pinch"),
        _demo("b", "bowl", "pinch", grasps=80),
        _demo("c", "apple", "pinch"),
        _demo("d", "mug", "hook"),  # the only hook demo: retrieval has no choice
    ]
    assert [d.demo_id for d in needing_validation(demos)] == ["a", "c"]


def test_layouts_argument():
    assert validation_layouts_arg("2") == (0, 1)
    assert validation_layouts_arg("0,3") == (0, 3)
    for bad in ("x", "0", "1,1", str(MAX_VALIDATION_LAYOUT + 2), f"0,{MAX_VALIDATION_LAYOUT + 1}"):
        with pytest.raises(argparse.ArgumentTypeError, match="--layouts"):
            validation_layouts_arg(bad)


def test_the_quick_demo_set_is_one_table_spec_per_needed_primitive_and_comes_first():
    from lensdff.app.main_job import needed_primitives
    from lensdff.app.plan import QUICK_DEMOS, quick_first

    specs = demo_specs()
    assert set(QUICK_DEMOS) <= {spec for _, spec in specs}
    assert sorted(s.primitive for s in QUICK_DEMOS) == sorted(needed_primitives())
    ordered = quick_first(specs)
    assert [spec for _, spec in ordered[: len(QUICK_DEMOS)]] == [
        spec for _, spec in specs if spec in QUICK_DEMOS
    ]
    assert sorted(map(str, ordered)) == sorted(map(str, specs))  # nothing lost or added


def test_the_tally_chart_is_a_png_with_a_bar_per_measured_demo(tmp_path):
    from lensdff.app.validation import Tally, tally_chart, tally_table

    tallies = {
        "a": Tally(_demo("a", "mug", "pinch"), held=30, grasps=80, targets=8),
        "b": Tally(_demo("b", "bowl", "pinch"), held=50, grasps=80, targets=8),
        "c": Tally(_demo("c", "mug", "hook")),  # nothing to try it on: no bar
    }
    path = tally_chart(tallies, tmp_path / "chart.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5_000
    table = tally_table(tallies).splitlines()
    assert table[1].startswith("c ") and "-" in table[1]  # hook first, no rate
    assert table[2].startswith("b ") and "62.5 %" in table[2]


def _tripod_tallies(held: dict[str, int], grasps: int, layouts: set[int]):
    from lensdff.app.validation import Tally

    objects = {"bowl": "bowl", "water": "water bottle", "mug": "mug"}
    return {
        name: Tally(
            _demo(name, objects[name], "tripod"), held=h, grasps=grasps, layouts=set(layouts)
        )
        for name, h in held.items()
    }


def test_demos_within_a_standard_error_of_the_leader_are_too_close_to_tell_apart():
    from lensdff.app.validation import close_to_leader, rate_gap_standard_error

    tallies = _tripod_tallies({"water": 61, "bowl": 64, "mug": 45}, 120, {0, 1, 2})
    pooled = 125 / 240
    se = rate_gap_standard_error(tallies["bowl"], tallies["water"])
    assert se == pytest.approx((pooled * (1 - pooled) * 2 / 120) ** 0.5)
    # 3 grasps of 120 is 0.4 standard errors; the mug's 19 fewer are 2.4.
    assert [t.demo.demo_id for t in close_to_leader(list(tallies.values()), 1.0)] == [
        "bowl",
        "water",
    ]
    assert close_to_leader(list(tallies.values()), 0.0) == []
    apart = _tripod_tallies({"water": 88, "bowl": 60}, 160, {0, 1})
    assert close_to_leader(list(apart.values()), 1.0) == []
    alone = _tripod_tallies({"water": 10, "bowl": 0}, 120, {0})
    alone["bowl"].grasps = 0  # never measured: not a contender
    assert close_to_leader(list(alone.values()), 1.0) == []


def test_close_demos_get_the_next_layout_together_until_none_is_left():
    from lensdff.app.validation import separating_jobs

    tallies = _tripod_tallies({"water": 61, "bowl": 64, "mug": 45}, 120, {0, 1, 2})
    jobs = separating_jobs(tallies, num_grasps=10, standard_errors=1.0)
    tripod_specs = [spec for _, spec in demo_specs() if spec.primitive == "tripod"]
    assert {job.layout for job in jobs} == {3} and len(jobs) == len(tripod_specs)
    for job in jobs:
        assert {d.demo_id for d in job.demos} <= {"bowl", "water"}
        assert all(d.object_name != job.spec.object_name for d in job.demos)
    last = _tripod_tallies({"water": 61, "bowl": 64}, 120, {MAX_VALIDATION_LAYOUT})
    assert separating_jobs(last, num_grasps=10, standard_errors=1.0) == []


def test_validation_adds_rounds_only_while_the_leaders_are_too_close(monkeypatch):
    from lensdff.app import validation

    rates = {}  # demo_id -> held of 10 per request

    def fake_job(client, job, tallies, num_grasps, timeout_s, progress):
        for demo in job.demos:
            tally = tallies[demo.demo_id]
            tally.held += rates[demo.demo_id]
            tally.grasps += num_grasps
            tally.layouts.add(job.layout)

    monkeypatch.setattr(validation, "_validate_job", fake_job)
    bowl, water = _demo("bowl", "bowl", "tripod"), _demo("water", "water bottle", "tripod")
    rounds: list[int] = []

    rates.update(bowl=5, water=5)  # a true tie: every layout there is
    tied = validation.validate_demos(object(), [bowl, water], layouts=(0, 1), more=rounds.append)
    assert tied["bowl"].layouts == set(range(MAX_VALIDATION_LAYOUT + 1)) == tied["water"].layouts
    assert len(rounds) == MAX_VALIDATION_LAYOUT + 1 - 3  # the 100-grasp minimum gave 0-2

    rates.update(bowl=7, water=4)  # apart after the first layouts: no extra round
    rounds.clear()
    apart = validation.validate_demos(object(), [bowl, water], layouts=(0, 1), more=rounds.append)
    assert rounds == [] and apart["bowl"].layouts == {0, 1, 2}
    rates.update(bowl=5, water=5)  # tied, but the extra rounds turned off
    off = validation.validate_demos(object(), [bowl, water], layouts=(0, 1), standard_errors=0)
    assert off["water"].layouts == {0, 1, 2}

    # `lensdff tune demos` (its progress bar grown by each round) runs the same rounds.
    bar = validation.run_validation(object(), [bowl, water], num_grasps=10, layouts=(0, 1))
    assert bar["bowl"].grasps == 40 * (MAX_VALIDATION_LAYOUT + 1)


def test_separate_argument():
    from lensdff.app.tune import standard_errors_arg

    assert standard_errors_arg("1.5") == 1.5 and standard_errors_arg("0") == 0.0
    for bad in ("-1", "nan", "inf", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match="--separate"):
            standard_errors_arg(bad)
