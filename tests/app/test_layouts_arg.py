"""`--layouts`: a count, a list or a range of scene layouts, and nothing else."""

from __future__ import annotations

import argparse

import pytest
from lensdff.app.bench import MAX_LAYOUT, layout_seed
from lensdff.app.main_job import add_arguments, layouts_arg
from lensdff.app.plan import TEST_SCENES
from lensdff.perception.training import TRAINING_SEED_MIN


@pytest.mark.parametrize(
    ("text", "layouts"),
    [("3", (0, 1, 2)), ("1", (0,)), ("3,5", (3, 5)), ("7", tuple(range(7))), ("3-5", (3, 4, 5))],
)
def test_layouts_are_a_count_a_list_or_a_range(text: str, layouts: tuple[int, ...]) -> None:
    assert layouts_arg(text) == layouts


@pytest.mark.parametrize(
    "text",
    ["", "0", "x", "3,,4", "5-3", "-1", "2,2", "1.5", f"0,{MAX_LAYOUT}", f"{MAX_LAYOUT + 1}"],
)
def test_bad_layouts_are_refused_with_what_is_accepted(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match="--layouts"):
        layouts_arg(text)


def test_the_command_line_reads_a_layout_list() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser, main_job=False)
    assert parser.parse_args(["--layouts", "3-4"]).layouts == (3, 4)
    assert parser.parse_args([]).layouts is None


def test_every_allowed_layout_stays_below_the_perception_training_seeds() -> None:
    assert max(layout_seed(scene, MAX_LAYOUT - 1) for scene in TEST_SCENES) < TRAINING_SEED_MIN
