"""The benchmark's objects, prompts and primitives: one table (docs/benchmark.md).

Demo objects and test objects are disjoint, as in the paper (10 demo objects in 5 demo
scenes; 12 test objects in 4 test scenes of 3). Each test target is prompted by name with
a primitive suited to it; its demos are those of the same primitive on other objects.
Scene seeds: demo scenes 1000+, test scenes 2000+ (layout seeds 0, 1, 2 ... add to them);
the embedded vision model trains on seeds >= 100000, so none of these were seen.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DemoSpec:
    object_name: str
    primitive: str
    prompt: str


@dataclass(frozen=True)
class DemoScene:
    seed: int
    objects: tuple[str, str]
    demos: tuple[DemoSpec, ...]


@dataclass(frozen=True)
class TestTarget:
    object_name: str
    primitive: str
    prompt: str


@dataclass(frozen=True)
class TestScene:
    seed: int
    targets: tuple[TestTarget, TestTarget, TestTarget]

    @property
    def objects(self) -> list[str]:
        return [t.object_name for t in self.targets]


DEMO_SCENE_SEED = 1000
TEST_SCENE_SEED = 2000

DEMO_SCENES: tuple[DemoScene, ...] = (
    DemoScene(
        DEMO_SCENE_SEED + 0,
        ("mug", "water bottle"),
        (
            DemoSpec("mug", "cylindrical", "a mug"),
            DemoSpec("mug", "hook", "the handle of a mug"),
            DemoSpec("mug", "pinch", "the handle of a mug"),
            DemoSpec("water bottle", "cylindrical", "a water bottle"),
            DemoSpec("water bottle", "tripod", "a water bottle"),
            DemoSpec("mug", "tripod", "a mug"),
            DemoSpec("water bottle", "pinch", "a water bottle"),
        ),
    ),
    DemoScene(
        DEMO_SCENE_SEED + 1,
        ("cracker box", "apple"),
        (
            DemoSpec("cracker box", "lumbrical", "a cracker box"),
            DemoSpec("cracker box", "cylindrical", "a cracker box"),
            DemoSpec("apple", "tripod", "an apple"),
            DemoSpec("apple", "pinch", "an apple"),
            DemoSpec("cracker box", "pinch", "a cracker box"),
            DemoSpec("apple", "cylindrical", "an apple"),
        ),
    ),
    DemoScene(
        DEMO_SCENE_SEED + 2,
        ("hammer", "banana"),
        (
            DemoSpec("hammer", "hook", "the handle of a hammer"),
            DemoSpec("hammer", "cylindrical", "the handle of a hammer"),
            DemoSpec("banana", "pinch", "a banana"),
            DemoSpec("banana", "cylindrical", "a banana"),
            DemoSpec("banana", "tripod", "a banana"),
        ),
    ),
    DemoScene(
        DEMO_SCENE_SEED + 3,
        ("bowl", "gum package"),
        (
            DemoSpec("bowl", "lumbrical", "a bowl"),
            DemoSpec("bowl", "pinch", "a bowl"),
            DemoSpec("bowl", "tripod", "a bowl"),
            DemoSpec("gum package", "pinch", "a gum package"),
            DemoSpec("gum package", "lumbrical", "a gum package"),
        ),
    ),
    DemoScene(
        DEMO_SCENE_SEED + 4,
        ("pitcher", "spatula"),
        (
            DemoSpec("pitcher", "hook", "the handle of a pitcher"),
            DemoSpec("pitcher", "cylindrical", "a pitcher"),
            DemoSpec("pitcher", "pinch", "the handle of a pitcher"),
            DemoSpec("pitcher", "lumbrical", "a pitcher"),
            DemoSpec("spatula", "pinch", "a spatula"),
            DemoSpec("spatula", "cylindrical", "the handle of a spatula"),
        ),
    ),
)

TEST_SCENES: tuple[TestScene, ...] = (
    TestScene(
        TEST_SCENE_SEED + 0,
        (
            TestTarget("soup can", "cylindrical", "the soup can"),
            TestTarget("sugar box", "lumbrical", "the sugar box"),
            TestTarget("plum", "tripod", "the plum"),
        ),
    ),
    TestScene(
        TEST_SCENE_SEED + 1,
        (
            TestTarget("mustard bottle", "cylindrical", "the mustard bottle"),
            TestTarget("jello box", "pinch", "the jello box"),
            TestTarget("strawberry", "tripod", "the strawberry"),
        ),
    ),
    TestScene(
        TEST_SCENE_SEED + 2,
        (
            TestTarget("potted meat can", "cylindrical", "the potted meat can"),
            TestTarget("screwdriver", "pinch", "the screwdriver"),
            TestTarget("teddy bear", "cylindrical", "the teddy bear"),
        ),
    ),
    TestScene(
        TEST_SCENE_SEED + 3,
        (
            TestTarget("drill", "cylindrical", "the handle of the drill"),
            TestTarget("dustpan", "hook", "the handle of the dustpan"),
            TestTarget("headphones", "hook", "the headphones"),
        ),
    ),
)

DEMO_OBJECTS = frozenset(o for scene in DEMO_SCENES for o in scene.objects)
TEST_OBJECTS = frozenset(o for scene in TEST_SCENES for o in scene.objects)
assert not DEMO_OBJECTS & TEST_OBJECTS, "demo and test objects must be disjoint"


# The quick main job's demo set, one per primitive: the demo of each primitive that held
# most often on the *other demo objects* in the `lensdff tune demos` run it was chosen from
# (docs/benchmark.md, "Demo retrieval", "Edge-on lumbrical", "The demo tallies again"; no test
# object took part; which demo leads can move between recordings and planners). If one
# cannot be recorded, the next spec of its primitive in DEMO_SCENES' order is.
QUICK_DEMOS: tuple[DemoSpec, ...] = (
    DemoSpec("water bottle", "cylindrical", "a water bottle"),
    DemoSpec("mug", "hook", "the handle of a mug"),
    DemoSpec("pitcher", "pinch", "the handle of a pitcher"),
    DemoSpec("water bottle", "tripod", "a water bottle"),
    DemoSpec("cracker box", "lumbrical", "a cracker box"),
)


def demo_specs() -> list[tuple[DemoScene, DemoSpec]]:
    return [(scene, spec) for scene in DEMO_SCENES for spec in scene.demos]


def quick_first(specs: list[tuple[DemoScene, DemoSpec]]) -> list[tuple[DemoScene, DemoSpec]]:
    """`specs` with those of QUICK_DEMOS first (in their table order), the rest after."""
    return sorted(specs, key=lambda scene_spec: scene_spec[1] not in QUICK_DEMOS)
