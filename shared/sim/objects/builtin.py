"""The built-in object categories: YCB-like household objects, tools, fruit and toys.

Each builder takes the dimensions a seed drew (metres, or a unitless `scale`) and returns
named parts made of convex pieces (see `shapes.py`), in the category's canonical resting
pose; the library then moves the base to z = 0 and centres the bounding box on the z axis.
Sizes follow the YCB object set where it has the object (soup can r 33 mm x 101 mm,
mustard bottle 175 mm, ...); masses are the real objects' at the middle of each size range.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import trimesh
from lensdff.shared.sim.objects import shapes
from lensdff.shared.sim.objects.model import ObjectCategory, PartSpec
from scipy.interpolate import PchipInterpolator

STEEL = 7.0  # density relative to the wood/plastic part of the same tool


def _smooth_profile(control_rz: np.ndarray, count: int) -> np.ndarray:
    """`count` (radius, z) points on a monotone cubic through coarse control points."""
    control = np.asarray(control_rz, dtype=np.float64)
    z = np.linspace(control[0, 1], control[-1, 1], count)
    return np.stack([PchipInterpolator(control[:, 1], control[:, 0])(z), z], axis=1)


def _floored(pieces: list[trimesh.Trimesh], floor_z_m: float) -> list[trimesh.Trimesh]:
    """Each piece with its vertices below `floor_z_m` lifted onto it: a flat resting face."""
    out = []
    for piece in pieces:
        vertices = piece.vertices.copy()
        vertices[:, 2] = np.maximum(vertices[:, 2], floor_z_m)
        out.append(shapes.hull(vertices))
    return out


def _rotated(pieces: list[trimesh.Trimesh], T: np.ndarray) -> list[trimesh.Trimesh]:
    return [shapes.transformed(piece, T) for piece in pieces]


def _loop_handle(
    attach_x_m: float,
    center_z_m: float,
    reach_m: float,
    half_height_m: float,
    tube_radius_m: float,
    width_ratio: float,
    segments: int,
) -> list[trimesh.Trimesh]:
    """A C-shaped handle on the +x side, both ends sunk into a wall at x = `attach_x_m`."""
    angles = np.linspace(-0.5 * np.pi, 0.5 * np.pi, segments + 1)
    path = np.stack(
        [
            attach_x_m + reach_m * np.cos(angles),
            np.zeros_like(angles),
            center_z_m + half_height_m * np.sin(angles),
        ],
        axis=1,
    )
    return shapes.swept_tube(
        path, tube_radius_m, sections=10, squash=width_ratio, normal_hint=(0.0, 1.0, 0.0)
    )


# ---- containers ----------------------------------------------------------------------
def build_mug(d: Mapping[str, float]) -> list[PartSpec]:
    r, h, wall = d["radius"], d["height"], d["wall"]
    body = shapes.revolved_shell(np.array([[r, 0.0], [r, h]]), wall, staves=16)
    bottom = shapes.cylinder(r - wall + 0.001, 0.008, center_m=(0, 0, 0.004))
    handle = _loop_handle(
        attach_x_m=r - 0.5 * wall,
        center_z_m=0.52 * h,
        reach_m=d["handle_reach"],
        half_height_m=0.34 * h,
        tube_radius_m=0.005,
        width_ratio=1.4,
        segments=8,
    )
    return [PartSpec("body", body + [bottom]), PartSpec("handle", handle)]


def build_pitcher(d: Mapping[str, float]) -> list[PartSpec]:
    r, h, wall = d["radius"], d["height"], 0.004
    profile = np.array([[0.9 * r, 0.0], [r, 0.45 * h], [0.88 * r, h]])
    body = shapes.revolved_shell(profile, wall, staves=16)
    bottom = shapes.cylinder(0.9 * r - wall + 0.001, 0.006, center_m=(0, 0, 0.003))
    handle = _loop_handle(
        attach_x_m=0.93 * r - 0.5 * wall,
        center_z_m=0.58 * h,
        reach_m=0.055,
        half_height_m=0.3 * h,
        tube_radius_m=0.0075,
        width_ratio=1.3,
        segments=10,
    )
    return [PartSpec("body", body + [bottom]), PartSpec("handle", handle)]


def build_bowl(d: Mapping[str, float]) -> list[PartSpec]:
    r, h = d["radius"], d["height"]
    rb = 0.45 * r
    profile = np.array(
        [[rb, 0.0], [rb + 0.5 * (r - rb), 0.3 * h], [rb + 0.85 * (r - rb), 0.68 * h], [r, h]]
    )
    lower = shapes.revolved_shell(profile[:3], 0.004, staves=12)
    rim = shapes.revolved_shell(profile[2:], 0.004, staves=12)
    bottom = shapes.cylinder(rb, 0.005, center_m=(0, 0, 0.0025))
    return [PartSpec("body", lower + [bottom]), PartSpec("rim", rim)]


def build_frying_pan(d: Mapping[str, float]) -> list[PartSpec]:
    rb, wall_h = d["radius"], 0.04
    wall = shapes.revolved_shell(np.array([[rb, 0.0], [rb + 0.015, wall_h]]), 0.004, staves=16)
    bottom = shapes.cylinder(rb, 0.005, center_m=(0, 0, 0.0025))
    start = rb + 0.008
    path = np.array(
        [
            [start, 0, 0.03],
            [start + 0.5 * d["handle_length"], 0, 0.042],
            [start + d["handle_length"], 0, 0.052],
        ]
    )
    handle = shapes.swept_tube(path, 0.011, sections=10, squash=0.65, normal_hint=(0, 0, 1))
    return [
        PartSpec("pan", wall + [bottom], relative_density=3.0),
        PartSpec("handle", handle, colour="black"),
    ]


# ---- cans, bottles and boxes ---------------------------------------------------------
def build_soup_can(d: Mapping[str, float]) -> list[PartSpec]:
    return [
        PartSpec(
            "body", [shapes.cylinder(d["radius"], d["height"], center_m=(0, 0, d["height"] / 2))]
        )
    ]


def build_potted_meat_can(d: Mapping[str, float]) -> list[PartSpec]:
    sx, sy, h = d["length"], d["width"], d["height"]
    lid_h = 0.005
    body = shapes.rounded_box((sx, sy, h - lid_h), 0.012, center_m=(0, 0, (h - lid_h) / 2))
    lid = shapes.rounded_box(
        (sx - 0.002, sy - 0.002, lid_h + 0.001), 0.011, center_m=(0, 0, h - lid_h / 2 - 0.0005)
    )
    return [PartSpec("body", [body]), PartSpec("lid", [lid], colour="silver")]


def build_mustard_bottle(d: Mapping[str, float]) -> list[PartSpec]:
    r, h, squash = d["radius"], d["height"], d["depth_ratio"]
    body_h = 0.86 * h
    profile = np.array(
        [
            [0.9 * r, 0.0],
            [r, 0.1 * body_h],
            [r, 0.62 * body_h],
            [0.92 * r, 0.78 * body_h],
            [0.55 * r, 0.93 * body_h],
            [0.36 * r, body_h],
        ]
    )
    body = shapes.revolved_solid(profile, sections=24, scale_xy=(1.0, squash))
    cap = shapes.cylinder(0.34 * r, 0.09 * h, center_m=(0, 0, body_h + 0.04 * h))
    nozzle = shapes.cone_tip(
        0.12 * r, 0.06 * h, (0, 0, body_h + 0.085 * h), (0, 0, 1), tip_radius_m=0.003
    )
    return [PartSpec("body", body), PartSpec("cap", [cap, nozzle], colour="red")]


def build_water_bottle(d: Mapping[str, float]) -> list[PartSpec]:
    r, h = d["radius"], d["height"]
    body_h = 0.9 * h
    profile = np.array(
        [
            [0.94 * r, 0.0],
            [r, 0.05 * body_h],
            [r, 0.72 * body_h],
            [0.85 * r, 0.84 * body_h],
            [0.48 * r, 0.96 * body_h],
            [0.45 * r, body_h],
        ]
    )
    body = shapes.revolved_solid(profile, sections=24)
    cap = shapes.cylinder(0.5 * r, 0.1 * h + 0.002, center_m=(0, 0, body_h + 0.05 * h - 0.001))
    return [PartSpec("body", body), PartSpec("cap", [cap], colour="white")]


def _box_builder(name: str):
    def build(d: Mapping[str, float]) -> list[PartSpec]:
        return [
            PartSpec(
                "body",
                [shapes.box((d["length"], d["width"], d["height"]), (0, 0, d["height"] / 2))],
            )
        ]

    build.__name__ = f"build_{name.replace(' ', '_')}"
    return build


# ---- tools ---------------------------------------------------------------------------
def build_hammer(d: Mapping[str, float]) -> list[PartSpec]:
    length, head_w = d["handle_length"], d["head_width"]
    r, squash = 0.014, 0.75
    axis_z = r * squash
    path = np.array([[0.0, 0, axis_z], [0.5 * length, 0, axis_z], [length, 0, axis_z]])
    handle = shapes.swept_tube(
        path, np.array([0.0125, 0.014, 0.0145]), sections=12, squash=squash, normal_hint=(0, 0, 1)
    )
    head_h = 0.026
    x_head = length + 0.008
    block = shapes.box((0.026, 0.5 * head_w, head_h), (x_head, 0.0, head_h / 2))
    face = shapes.cylinder(
        0.0135, 0.25 * head_w, center_m=(x_head, 0.35 * head_w, 0.0135), axis=(0, 1, 0)
    )
    claw = shapes.hull(
        np.array(
            [
                [x_head - 0.013, -0.24 * head_w, 0.0],
                [x_head + 0.013, -0.24 * head_w, 0.0],
                [x_head - 0.013, -0.24 * head_w, head_h],
                [x_head + 0.013, -0.24 * head_w, head_h],
                [x_head - 0.006, -0.5 * head_w, 0.0],
                [x_head + 0.006, -0.5 * head_w, 0.0],
                [x_head - 0.006, -0.5 * head_w, 0.008],
                [x_head + 0.006, -0.5 * head_w, 0.008],
            ]
        )
    )
    return [
        PartSpec("handle", handle),
        PartSpec("head", [block, face, claw], colour="silver", relative_density=STEEL),
    ]


def build_spatula(d: Mapping[str, float]) -> list[PartSpec]:
    blade_l, blade_w, handle_l = d["blade_length"], d["blade_width"], d["handle_length"]
    blade = shapes.box((blade_l, blade_w, 0.003), (blade_l / 2, 0, 0.0015))
    neck = shapes.swept_bar(
        np.array([[0.01, 0, 0.0015], [-0.035, 0, 0.011]]), 0.022, 0.004, width_axis=(0, 1, 0)
    )
    r, squash = 0.011, 0.6
    path = np.array(
        [
            [-0.03, 0, 0.014],
            [-0.03 - 0.5 * handle_l, 0, 0.5 * (0.014 + r * squash)],
            [-0.03 - handle_l, 0, r * squash],
        ]
    )
    handle = shapes.swept_tube(path, r, sections=12, squash=squash, normal_hint=(0, 0, 1))
    return [
        PartSpec("blade", [blade] + neck, colour="silver", relative_density=2.0),
        PartSpec("handle", handle),
    ]


def build_screwdriver(d: Mapping[str, float]) -> list[PartSpec]:
    hl, r, sl = d["handle_length"], d["handle_radius"], d["shaft_length"]
    sections = 8
    # The octagon is turned so that a face, not a corner, lies on the table.
    axis_z = r * np.cos(np.pi / sections)
    path = np.array(
        [[0.0, 0, axis_z], [0.15 * hl, 0, axis_z], [0.7 * hl, 0, axis_z], [hl, 0, axis_z]]
    )
    radii = np.array([0.85 * r, r, r, 0.8 * r])
    handle = shapes.swept_tube(
        path, radii, sections=sections, normal_hint=(0, 0, 1), phase_rad=np.pi / sections
    )
    shaft = shapes.cylinder(
        0.003, sl, center_m=(hl + sl / 2 - 0.005, 0, axis_z), axis=(1, 0, 0), sections=12
    )
    tip = shapes.cone_tip(
        0.003, 0.008, (hl + sl - 0.005, 0, axis_z), (1, 0, 0), tip_radius_m=0.0008
    )
    return [
        PartSpec("handle", handle),
        PartSpec("shaft", [shaft, tip], colour="silver", relative_density=STEEL),
    ]


def build_drill(d: Mapping[str, float]) -> list[PartSpec]:
    s = d["scale"]
    battery = shapes.rounded_box(
        (0.078 * s, 0.066 * s, 0.045 * s), 0.01 * s, center_m=(0, 0, 0.0225 * s)
    )
    grip = shapes.hull(
        np.array(
            [
                [x, y, z]
                for x in (-0.016 * s, 0.022 * s)
                for y in (-0.017 * s, 0.017 * s)
                for z in (0.04 * s,)
            ]
            + [[x, y, 0.165 * s] for x in (-0.03 * s, 0.008 * s) for y in (-0.019 * s, 0.019 * s)]
        )
    )
    body_z = 0.185 * s
    motor = shapes.cylinder(
        0.032 * s, 0.16 * s, center_m=(0.035 * s, 0, body_z), axis=(1, 0, 0), sections=20
    )
    rear = shapes.ellipsoid((0.02 * s, 0.03 * s, 0.03 * s), (-0.045 * s, 0, body_z))
    chuck = shapes.cylinder(
        0.017 * s, 0.045 * s, center_m=(0.135 * s, 0, body_z), axis=(1, 0, 0), sections=16
    )
    return [
        PartSpec("body", [motor, rear]),
        PartSpec("handle", [grip], colour="black"),
        PartSpec("battery", [battery], colour="black", relative_density=1.5),
        PartSpec("chuck", [chuck], colour="grey", relative_density=STEEL / 2),
    ]


def build_dustpan(d: Mapping[str, float]) -> list[PartSpec]:
    depth, width, wall_h = d["depth"], d["width"], d["wall_height"]
    t = 0.004
    bottom = shapes.box((depth, width, t), (0, 0, t / 2))
    back = shapes.box((t, width, wall_h), (-depth / 2 + t / 2, 0, wall_h / 2))
    sides = []
    for side in (-1, 1):
        y_out, y_in = side * width / 2, side * (width / 2 - t)
        sides.append(
            shapes.hull(
                np.array(
                    [
                        [-depth / 2, y_out, 0],
                        [-depth / 2, y_in, 0],
                        [-depth / 2, y_out, wall_h],
                        [-depth / 2, y_in, wall_h],
                        [depth / 2, y_out, 0],
                        [depth / 2, y_in, 0],
                        [depth / 2, y_out, t],
                        [depth / 2, y_in, t],
                    ]
                )
            )
        )
    start = -depth / 2 + 0.003
    path = np.array(
        [
            [start, 0, 0.75 * wall_h],
            [start - 0.5 * d["handle_length"], 0, 0.75 * wall_h + 0.006],
            [start - d["handle_length"], 0, 0.75 * wall_h + 0.012],
        ]
    )
    handle = shapes.swept_tube(path, 0.012, sections=10, squash=0.75, normal_hint=(0, 0, 1))
    return [PartSpec("blade", [bottom, back] + sides), PartSpec("handle", handle)]


# ---- fruit ---------------------------------------------------------------------------
def build_banana(d: Mapping[str, float]) -> list[PartSpec]:
    bend_r, length, r_max = d["bend_radius"], d["length"], d["radius"]
    half_angle = 0.5 * length / bend_r
    phi = np.linspace(-half_angle, half_angle, 11)
    t = np.linspace(0.0, 1.0, len(phi))
    radii = np.maximum(r_max * np.sin(np.pi * np.clip(t, 0.04, 0.96)) ** 0.6, 0.004)
    path = np.stack(
        [bend_r * np.sin(phi), np.zeros_like(phi), bend_r * (1 - np.cos(phi)) + r_max], axis=1
    )
    segments = shapes.swept_tube(
        path, radii, sections=7, normal_hint=(0, 1, 0), floor_z_m=0.35 * r_max
    )
    stem_start = path[-1]
    direction = path[-1] - path[-2]
    direction /= np.linalg.norm(direction)
    stem = shapes.cylinder(
        0.0045,
        0.025,
        center_m=tuple(stem_start + 0.011 * direction),
        axis=tuple(direction),
        sections=8,
    )
    return [PartSpec("body", segments), PartSpec("stem", [stem], colour="brown")]


def build_strawberry(d: Mapping[str, float]) -> list[PartSpec]:
    length, r = d["length"], d["radius"]
    profile = _smooth_profile(
        np.array(
            [
                [0.12 * r, 0.0],
                [0.6 * r, 0.25 * length],
                [0.92 * r, 0.55 * length],
                [r, 0.8 * length],
                [0.75 * r, length],
            ]
        ),
        8,
    )
    lying = shapes.pose((0, 0, 0.9 * r), (0.0, 0.5 * np.pi, 0.0))  # tip at -x, calyx at +x
    body = _floored(
        _rotated(shapes.revolved_solid(profile, sections=16, scale_xy=(0.92, 1.0)), lying), 0.2 * r
    )
    calyx = shapes.transformed(
        shapes.cylinder(0.62 * r, 0.003, center_m=(0, 0, length + 0.0015), sections=10), lying
    )
    stem = shapes.transformed(
        shapes.cylinder(0.0015, 0.01, center_m=(0, 0, length + 0.007), sections=6), lying
    )
    return [PartSpec("body", body), PartSpec("leaves", [calyx, stem], colour="green")]


def build_plum(d: Mapping[str, float]) -> list[PartSpec]:
    r = d["radius"]
    body = shapes.ellipsoid(
        (r, 0.95 * r, 0.92 * r), (0, 0, 0.92 * r), subdivisions=2, floor_z_m=0.12 * r
    )
    stem = shapes.cylinder(0.0012, 0.01, center_m=(0, 0, 1.84 * r + 0.003), sections=6)
    return [PartSpec("body", [body]), PartSpec("stem", [stem], colour="brown")]


def build_apple(d: Mapping[str, float]) -> list[PartSpec]:
    r, h = d["radius"], d["height"]
    profile = _smooth_profile(
        np.array(
            [
                [0.45 * r, 0.0],
                [0.85 * r, 0.12 * h],
                [r, 0.42 * h],
                [0.93 * r, 0.72 * h],
                [0.6 * r, 0.94 * h],
                [0.2 * r, h],
            ]
        ),
        10,
    )
    body = shapes.revolved_solid(profile, sections=20)
    stem = shapes.cylinder(0.002, 0.018, center_m=(0, 0, h + 0.005), sections=6)
    return [PartSpec("body", body), PartSpec("stem", [stem], colour="brown")]


# ---- toys and gadgets ----------------------------------------------------------------
def build_teddy_bear(d: Mapping[str, float]) -> list[PartSpec]:
    s = d["scale"]

    def blob(radii, center, floor=None):
        return shapes.ellipsoid(
            tuple(s * np.asarray(radii)), tuple(s * np.asarray(center)), 2, floor
        )

    body = blob((0.042, 0.045, 0.055), (0.0, 0.0, 0.055), floor=0.012 * s)
    head = blob((0.038, 0.04, 0.036), (0.004, 0.0, 0.135))
    snout = blob((0.018, 0.018, 0.014), (0.038, 0.0, 0.126))
    ears = [blob((0.008, 0.014, 0.014), (0.0, side * 0.03, 0.166)) for side in (-1, 1)]
    arms = [blob((0.016, 0.016, 0.036), (0.012, side * 0.05, 0.075)) for side in (-1, 1)]
    legs = [
        blob((0.036, 0.018, 0.018), (0.035, side * 0.027, 0.018), floor=0.012 * s)
        for side in (-1, 1)
    ]
    return [
        PartSpec("body", [body]),
        PartSpec("head", [head, snout]),
        PartSpec("ears", ears),
        PartSpec("arms", arms),
        PartSpec("legs", legs),
    ]


def build_headphones(d: Mapping[str, float]) -> list[PartSpec]:
    band_r, cup_r = d["band_radius"], d["cup_radius"]
    cup_z = cup_r
    center_z = cup_z + 0.012
    angles = np.linspace(np.radians(-8.0), np.radians(188.0), 13)
    path = np.stack(
        [np.zeros_like(angles), band_r * np.cos(angles), center_z + band_r * np.sin(angles)], axis=1
    )
    band = shapes.swept_bar(path, 0.03, 0.008, width_axis=(1, 0, 0))
    cups = [
        shapes.ellipsoid(
            (0.85 * cup_r, 0.016, cup_r),
            (0.0, side * (band_r - 0.004), cup_z),
            floor_z_m=0.15 * cup_r,
        )
        for side in (-1, 1)
    ]
    return [PartSpec("headband", band), PartSpec("ear cups", cups, relative_density=1.5)]


BUILTIN_CATEGORIES: tuple[ObjectCategory, ...] = (
    ObjectCategory(
        name="mug",
        aliases=("cup", "coffee mug", "coffee cup", "tea cup", "teacup"),
        description="ceramic mug with a C-shaped handle",
        colours=(
            "white",
            "red",
            "blue",
            "green",
            "yellow",
            "black",
            "light blue",
            "orange",
            "pink",
        ),
        nominal_mass_kg=0.30,
        friction=0.6,
        build=build_mug,
        dimensions_m={
            "radius": (0.036, 0.044),
            "height": (0.085, 0.105),
            "wall": (0.004, 0.006),
            "handle_reach": (0.032, 0.04),
        },
    ),
    ObjectCategory(
        name="soup can",
        aliases=("soup", "can", "tin can", "tomato soup can", "soup tin"),
        description="cylindrical food can (YCB tomato soup can)",
        colours=("red", "orange", "green", "blue", "white"),
        nominal_mass_kg=0.35,
        friction=0.5,
        build=build_soup_can,
        dimensions_m={"radius": (0.031, 0.035), "height": (0.095, 0.106)},
    ),
    ObjectCategory(
        name="potted meat can",
        aliases=("meat can", "spam", "spam can", "potted meat", "tin of meat"),
        description="rounded rectangular can with a metal lid (YCB potted meat can)",
        colours=("blue", "navy", "yellow", "red", "green"),
        nominal_mass_kg=0.37,
        friction=0.5,
        build=build_potted_meat_can,
        dimensions_m={"length": (0.094, 0.102), "width": (0.048, 0.054), "height": (0.078, 0.086)},
    ),
    ObjectCategory(
        name="mustard bottle",
        aliases=("mustard", "mustard container", "squeeze bottle", "sauce bottle"),
        description="squeeze bottle with an oval body and a red cap (YCB mustard bottle)",
        colours=("yellow", "orange", "light green"),
        nominal_mass_kg=0.60,
        friction=0.5,
        build=build_mustard_bottle,
        dimensions_m={
            "radius": (0.04, 0.045),
            "height": (0.165, 0.19),
            "depth_ratio": (0.55, 0.65),
        },
    ),
    ObjectCategory(
        name="water bottle",
        aliases=("bottle", "plastic bottle", "drink bottle"),
        description="round plastic drink bottle with a cap",
        colours=("light blue", "blue", "green", "white", "pink"),
        nominal_mass_kg=0.50,
        friction=0.5,
        build=build_water_bottle,
        dimensions_m={"radius": (0.03, 0.036), "height": (0.19, 0.23)},
    ),
    ObjectCategory(
        name="sugar box",
        aliases=("sugar", "box of sugar", "sugar packet"),
        description="tall thin cardboard box, standing (YCB sugar box)",
        colours=("white", "yellow", "blue", "red"),
        nominal_mass_kg=0.51,
        friction=0.6,
        build=_box_builder("sugar box"),
        dimensions_m={"length": (0.085, 0.092), "width": (0.036, 0.04), "height": (0.17, 0.18)},
    ),
    ObjectCategory(
        name="cracker box",
        aliases=("crackers", "cracker", "box of crackers", "biscuit box", "cheez-it box"),
        description="large cardboard box, standing (YCB cracker box)",
        colours=("red", "yellow", "orange", "blue"),
        nominal_mass_kg=0.41,
        friction=0.6,
        build=_box_builder("cracker box"),
        dimensions_m={"length": (0.155, 0.162), "width": (0.058, 0.064), "height": (0.205, 0.215)},
    ),
    ObjectCategory(
        name="jello box",
        aliases=("jello", "jell-o box", "gelatin box", "jelly box", "pudding box"),
        description="small cardboard box standing on its long edge (YCB gelatin box)",
        colours=("red", "orange", "green", "purple", "pink", "blue"),
        nominal_mass_kg=0.10,
        friction=0.6,
        build=_box_builder("jello box"),
        dimensions_m={"length": (0.082, 0.088), "width": (0.026, 0.031), "height": (0.07, 0.076)},
    ),
    ObjectCategory(
        name="gum package",
        aliases=("gum", "chewing gum", "gum pack", "pack of gum"),
        description="small flat box lying on the table",
        colours=("green", "blue", "white", "pink", "light blue", "red"),
        nominal_mass_kg=0.04,
        friction=0.6,
        build=_box_builder("gum package"),
        dimensions_m={"length": (0.072, 0.085), "width": (0.028, 0.035), "height": (0.018, 0.024)},
    ),
    ObjectCategory(
        name="bowl",
        aliases=("dish", "salad bowl", "soup bowl", "cereal bowl"),
        description="round bowl with a rim, hollow (YCB bowl)",
        colours=("white", "blue", "red", "green", "yellow", "beige"),
        nominal_mass_kg=0.15,
        friction=0.5,
        build=build_bowl,
        dimensions_m={"radius": (0.072, 0.085), "height": (0.048, 0.06)},
    ),
    ObjectCategory(
        name="pitcher",
        aliases=("jug", "water jug", "pitcher base", "water pitcher"),
        description="tall hollow jug with a large handle (YCB pitcher base)",
        colours=("blue", "white", "red", "green", "light blue", "yellow"),
        nominal_mass_kg=0.25,
        friction=0.5,
        build=build_pitcher,
        dimensions_m={"radius": (0.05, 0.058), "height": (0.17, 0.21)},
    ),
    ObjectCategory(
        name="frying pan",
        aliases=("pan", "skillet", "frypan", "saucepan"),
        description="small frying pan with a long handle",
        colours=("black", "grey", "silver", "red", "blue"),
        nominal_mass_kg=0.60,
        friction=0.5,
        build=build_frying_pan,
        dimensions_m={"radius": (0.075, 0.09), "handle_length": (0.15, 0.18)},
    ),
    ObjectCategory(
        name="hammer",
        aliases=("claw hammer", "mallet"),
        description="claw hammer lying on the table: steel head, oval handle",
        colours=("brown", "tan", "red", "black", "yellow", "orange"),
        nominal_mass_kg=0.45,
        friction=0.6,
        build=build_hammer,
        dimensions_m={"handle_length": (0.25, 0.29), "head_width": (0.1, 0.12)},
    ),
    ObjectCategory(
        name="spatula",
        aliases=("turner", "fish slice", "kitchen spatula"),
        description="kitchen turner lying on the table: flat steel blade, raised handle",
        colours=("black", "red", "blue", "green", "white", "tan"),
        nominal_mass_kg=0.08,
        friction=0.5,
        build=build_spatula,
        dimensions_m={
            "blade_length": (0.085, 0.105),
            "blade_width": (0.065, 0.08),
            "handle_length": (0.15, 0.19),
        },
    ),
    ObjectCategory(
        name="screwdriver",
        aliases=("flat screwdriver", "screw driver", "flathead screwdriver"),
        description="screwdriver lying on the table: faceted handle, steel shaft",
        colours=("red", "yellow", "blue", "black", "orange", "green"),
        nominal_mass_kg=0.10,
        friction=0.6,
        build=build_screwdriver,
        dimensions_m={
            "handle_length": (0.09, 0.11),
            "handle_radius": (0.013, 0.016),
            "shaft_length": (0.08, 0.12),
        },
    ),
    ObjectCategory(
        name="drill",
        aliases=("power drill", "cordless drill", "electric drill"),
        description="cordless drill standing on its battery (YCB power drill)",
        colours=("yellow", "red", "blue", "green", "orange"),
        nominal_mass_kg=0.95,
        friction=0.7,
        build=build_drill,
        dimensions_m={"scale": (0.92, 1.08)},
    ),
    ObjectCategory(
        name="dustpan",
        aliases=("dust pan", "dust shovel"),
        description="hand dustpan: flat blade with back and side walls, handle behind",
        colours=("red", "blue", "green", "yellow", "grey", "black"),
        nominal_mass_kg=0.20,
        friction=0.5,
        build=build_dustpan,
        dimensions_m={
            "depth": (0.16, 0.2),
            "width": (0.2, 0.24),
            "wall_height": (0.045, 0.06),
            "handle_length": (0.1, 0.13),
        },
    ),
    ObjectCategory(
        name="banana",
        aliases=("bananas",),
        description="curved banana resting on its back, tapering ends",
        colours=("yellow", "light green"),
        nominal_mass_kg=0.12,
        friction=0.6,
        build=build_banana,
        dimensions_m={"bend_radius": (0.12, 0.16), "length": (0.17, 0.21), "radius": (0.016, 0.02)},
    ),
    ObjectCategory(
        name="strawberry",
        aliases=("strawberries", "berry"),
        description="strawberry lying on its side with a green calyx",
        colours=("red", "dark red"),
        nominal_mass_kg=0.022,
        friction=0.7,
        build=build_strawberry,
        dimensions_m={"length": (0.04, 0.05), "radius": (0.016, 0.02)},
    ),
    ObjectCategory(
        name="plum",
        aliases=("plums",),
        description="round plum, slightly flattened where it rests",
        colours=("purple", "dark red", "red"),
        nominal_mass_kg=0.065,
        friction=0.6,
        build=build_plum,
        dimensions_m={"radius": (0.024, 0.029)},
    ),
    ObjectCategory(
        name="apple",
        aliases=("apples",),
        description="apple with a stem",
        colours=("red", "green", "yellow", "light green"),
        nominal_mass_kg=0.18,
        friction=0.6,
        build=build_apple,
        dimensions_m={"radius": (0.035, 0.042), "height": (0.06, 0.072)},
    ),
    ObjectCategory(
        name="teddy bear",
        aliases=("teddy", "toy bear", "stuffed bear", "stuffed animal", "plush toy", "toy"),
        description="sitting plush bear: body, head, ears, arms, legs",
        colours=("brown", "tan", "beige", "white", "pink", "grey"),
        nominal_mass_kg=0.15,
        friction=0.9,
        build=build_teddy_bear,
        dimensions_m={"scale": (0.85, 1.15)},
    ),
    ObjectCategory(
        name="headphones",
        aliases=("headphone", "headset", "earphones", "over-ear headphones"),
        description="over-ear headphones standing on their ear cups, headband arched above",
        colours=("black", "white", "grey", "red", "blue", "silver"),
        nominal_mass_kg=0.25,
        friction=0.7,
        build=build_headphones,
        dimensions_m={"band_radius": (0.07, 0.085), "cup_radius": (0.033, 0.04)},
        caption_template="a pair of {colour} headphones",
        part_caption_template="the {part} of a pair of headphones",
    ),
)
