"""The built-in object categories: YCB-like household objects, tools, fruit and toys.

Each builder takes the dimensions a seed drew (metres, or a unitless `scale`) and returns
named parts made of convex pieces (see `shapes.py`), in the category's canonical resting
pose; the library then moves the base to z = 0 and centres the bounding box on the z axis.
Sizes follow the YCB object set where it has the object (soup can r 33 mm x 101 mm,
mustard bottle 175 mm, ...); masses are the real objects' at the middle of each size range.

The first 23 categories are the "train" split the shipped vision model was trained on; the
held-out and validation ones follow them, so library order and random scenes (drawn from
"train" only) are as they were (docs/perception.md).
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


# ---- held-out categories (docs/perception.md: never trained on, for reporting only) ------
def build_tumbler(d: Mapping[str, float]) -> list[PartSpec]:
    r, h, wall = d["radius"], d["height"], d["wall"]
    base_r = d["base_ratio"] * r
    body = shapes.revolved_shell(np.array([[base_r, 0.0], [r, h]]), wall, staves=16)
    bottom = shapes.cylinder(base_r - wall + 0.001, 0.006, center_m=(0, 0, 0.003))
    return [PartSpec("body", body + [bottom])]


def build_spray_bottle(d: Mapping[str, float]) -> list[PartSpec]:
    r, h, squash = d["radius"], d["height"], d["depth_ratio"]
    s = h / 0.26  # the sprayer is drawn for a 260 mm bottle and scaled with it
    body_h = 0.66 * h
    profile = np.array(
        [
            [0.95 * r, 0.0],
            [r, 0.06 * body_h],
            [r, 0.72 * body_h],
            [0.82 * r, 0.88 * body_h],
            [0.45 * r, 0.97 * body_h],
            [0.42 * r, body_h],
        ]
    )
    body = shapes.revolved_solid(profile, sections=24, scale_xy=(1.0, squash))
    collar = shapes.cylinder(0.44 * r, 0.022 * s, center_m=(0, 0, body_h + 0.009 * s))
    z0 = body_h + 0.018 * s  # underside of the sprayer head
    head = shapes.hull(
        np.array(
            [
                [x, side * y, z]
                for side in (-1, 1)
                for x, y, z in (
                    (-0.022 * s, 0.016 * s, z0),
                    (-0.026 * s, 0.015 * s, z0 + 0.055 * s),
                    (0.064 * s, 0.012 * s, z0 + 0.05 * s),
                    (0.064 * s, 0.012 * s, z0 + 0.028 * s),
                    (0.02 * s, 0.015 * s, z0),
                )
            ]
        )
    )
    trigger = shapes.hull(
        np.array(
            [
                [x, side * 0.007 * s, z]
                for side in (-1, 1)
                for x, z in (
                    (0.03 * s, z0 + 0.012 * s),
                    (0.046 * s, z0 + 0.012 * s),
                    (0.036 * s, z0 - 0.045 * s),
                    (0.046 * s, z0 - 0.042 * s),
                )
            ]
        )
    )
    nozzle = shapes.cylinder(
        0.0065 * s, 0.012 * s, center_m=(0.068 * s, 0, z0 + 0.039 * s), axis=(1, 0, 0)
    )
    return [
        PartSpec("body", body),
        PartSpec("sprayer", [collar, head], colour="white", relative_density=0.4),
        PartSpec("trigger", [trigger], colour="white", relative_density=0.6),
        PartSpec("nozzle", [nozzle], colour="black"),
    ]


def build_tape_roll(d: Mapping[str, float]) -> list[PartSpec]:
    r, w, t = d["radius"], d["width"], d["thickness"]
    tape = shapes.revolved_shell(np.array([[r, 0.0], [r, w]]), t, staves=20)
    core_r = r - t + 0.0005
    core = shapes.revolved_shell(np.array([[core_r, 0.0], [core_r, w]]), 0.003, staves=20)
    return [PartSpec("tape", tape), PartSpec("core", core, colour="tan", relative_density=0.5)]


def build_toy_car(d: Mapping[str, float]) -> list[PartSpec]:
    length, width, height = d["length"], d["width"], d["height"]
    wheel_r, wheel_w = 0.24 * height, 0.2 * width
    lower_low, lower_high = 0.55 * wheel_r, 0.6 * height
    lower = shapes.rounded_box(
        (length, width - 0.004, lower_high - lower_low),
        0.2 * width,
        center_m=(0, 0, 0.5 * (lower_low + lower_high)),
    )

    def cabin_points(z_low: float, z_high: float, half_y: float) -> np.ndarray:
        return np.array(
            [
                [x, side * half_y * (0.92 if z == z_high else 1.0), z]
                for side in (-1, 1)
                for x, z in (
                    (-0.32 * length, z_low),
                    (0.22 * length, z_low),
                    (-0.22 * length, z_high),
                    (0.06 * length, z_high),
                )
            ]
        )

    cabin = shapes.hull(cabin_points(lower_high - 0.002, height, 0.42 * width))
    z_glass = lower_high + 0.2 * (height - lower_high)
    windows = shapes.hull(
        cabin_points(z_glass, lower_high + 0.85 * (height - lower_high), 0.425 * width)
        * np.array([0.9, 1.0, 1.0])
    )
    wheels = [
        shapes.cylinder(
            wheel_r,
            wheel_w,
            center_m=(sx * 0.32 * length, sy * (0.5 * width - 0.5 * wheel_w + 0.001), wheel_r),
            axis=(0, 1, 0),
            sections=16,
        )
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return [
        PartSpec("body", [lower, cabin]),
        PartSpec("windows", [windows], colour="light blue", relative_density=0.5),
        PartSpec("wheels", wheels, colour="black"),
    ]


def build_kettle(d: Mapping[str, float]) -> list[PartSpec]:
    r, h = d["radius"], d["height"]
    profile = _smooth_profile(
        np.array(
            [
                [0.86 * r, 0.0],
                [0.97 * r, 0.12 * h],
                [r, 0.4 * h],
                [0.9 * r, 0.72 * h],
                [0.64 * r, 0.93 * h],
                [0.52 * r, h],
            ]
        ),
        9,
    )
    body = shapes.revolved_solid(profile, sections=24)
    lid = shapes.cylinder(0.5 * r, 0.012, center_m=(0, 0, h + 0.005), sections=24)
    knob = shapes.ellipsoid((0.013, 0.013, 0.011), (0, 0, h + 0.015))
    angles = np.linspace(0.0, np.pi, 11)
    handle_path = np.stack(
        [
            0.62 * r * np.cos(angles),
            np.zeros_like(angles),
            0.9 * h + d["handle_height"] * np.sin(angles),
        ],
        axis=1,
    )
    handle = shapes.swept_tube(
        handle_path, 0.0085, sections=10, squash=0.8, normal_hint=(0.0, 1.0, 0.0)
    )
    spout_path = np.array(
        [
            [0.72 * r, 0.0, 0.28 * h],
            [r + 0.012, 0.0, 0.38 * h],
            [r + 0.034, 0.0, 0.52 * h],
            [r + 0.05, 0.0, 0.66 * h],
        ]
    )
    spout = shapes.swept_tube(
        spout_path,
        np.array([0.017, 0.013, 0.0105, 0.0085]),
        sections=10,
        normal_hint=(0.0, 1.0, 0.0),
    )
    return [
        PartSpec("body", body),
        PartSpec("lid", [lid, knob]),
        PartSpec("handle", handle, colour="black"),
        PartSpec("spout", spout),
    ]


def build_flashlight(d: Mapping[str, float]) -> list[PartSpec]:
    length, r = d["length"], d["barrel_radius"]
    big_r = d["head_ratio"] * r
    sections, phase = 8, np.pi / 8  # octagons resting on a face, as a torch does not roll
    head_l, flare_l = 0.2 * length, 0.08 * length
    x_flare = length - head_l - flare_l

    def tube(x0: float, x1: float, r0: float, r1: float) -> list[trimesh.Trimesh]:
        path = np.array([[x0, 0.0, 0.0], [x1, 0.0, 0.0]])
        return shapes.swept_tube(
            path, np.array([r0, r1]), sections=sections, normal_hint=(0, 0, 1), phase_rad=phase
        )

    barrel = tube(0.0, x_flare + 0.001, r, r)
    x_head = x_flare + flare_l - 0.001
    head = tube(x_flare, x_flare + flare_l, r, big_r) + tube(x_head, length, big_r, big_r)
    lens = shapes.cylinder(
        0.8 * big_r, 0.002, center_m=(length + 0.0005, 0, 0), axis=(1, 0, 0), sections=16
    )
    button = shapes.box((0.014, 0.009, 0.006), (x_flare - 0.025, 0, r * np.cos(phase) + 0.002))
    # Lie on the barrel's tail end and the head's back edge: tilt the head end up.
    tilt = np.arctan2((big_r - r) * np.cos(phase), x_head)
    lying = shapes.pose((0, 0, 0), (0.0, -tilt, 0.0))
    return [
        PartSpec("body", _rotated(barrel, lying)),
        PartSpec("head", _rotated(head, lying)),
        PartSpec("lens", _rotated([lens], lying), colour="white"),
        PartSpec("button", _rotated([button], lying), colour="grey"),
    ]


def build_sponge(d: Mapping[str, float]) -> list[PartSpec]:
    length, width, height, pad = d["length"], d["width"], d["height"], d["pad"]
    body = shapes.rounded_box(
        (length, width, height - pad), 0.006, center_m=(0, 0, 0.5 * (height - pad))
    )
    scourer = shapes.rounded_box(
        (length - 0.001, width - 0.001, pad + 0.001),
        0.0055,
        center_m=(0, 0, height - 0.5 * pad - 0.0005),
    )
    return [
        PartSpec("body", [body]),
        PartSpec("scourer", [scourer], colour="dark green", relative_density=3.0),
    ]


def build_remote_control(d: Mapping[str, float]) -> list[PartSpec]:
    length, width, height = d["length"], d["width"], d["height"]
    body = shapes.rounded_box((length, width, height), 0.3 * width, center_m=(0, 0, height / 2))
    key_r, key_h = 0.0036, 0.003
    buttons = [
        shapes.cylinder(
            key_r,
            key_h,
            center_m=(x, y, height + 0.5 * key_h - 0.001),
            sections=10,
        )
        for x in np.linspace(-0.3 * length, 0.12 * length, 4)
        for y in (-0.25 * width, 0.0, 0.25 * width)
    ]
    power = shapes.cylinder(
        0.0048, key_h, center_m=(0.36 * length, 0.2 * width, height + 0.5 * key_h - 0.001)
    )
    return [
        PartSpec("body", [body]),
        PartSpec("buttons", buttons, colour="grey"),
        PartSpec("power button", [power], colour="red"),
    ]


# ---- validation categories (docs/perception.md: for tuning open-set rules only) ----------
def build_jar(d: Mapping[str, float]) -> list[PartSpec]:
    r, h = d["radius"], d["height"]
    body_h = 0.86 * h
    profile = np.array(
        [
            [0.93 * r, 0.0],
            [r, 0.06 * body_h],
            [r, 0.8 * body_h],
            [0.9 * r, 0.93 * body_h],
            [0.86 * r, body_h],
        ]
    )
    body = shapes.revolved_solid(profile, sections=24)
    lid_h = h - body_h + 0.002
    lid = shapes.cylinder(0.92 * r, lid_h, center_m=(0, 0, body_h - 0.002 + lid_h / 2), sections=24)
    return [PartSpec("body", body), PartSpec("lid", [lid], colour="silver", relative_density=0.5)]


def build_rubber_duck(d: Mapping[str, float]) -> list[PartSpec]:
    s = d["scale"]

    def blob(radii, center, floor=None):
        return shapes.ellipsoid(
            tuple(s * np.asarray(radii)), tuple(s * np.asarray(center)), 2, floor
        )

    body = blob((0.044, 0.034, 0.028), (0.0, 0.0, 0.028), floor=0.008 * s)
    tail = blob((0.014, 0.016, 0.014), (-0.036, 0.0, 0.046))
    head = blob((0.022, 0.021, 0.022), (0.022, 0.0, 0.07))
    beak = blob((0.014, 0.011, 0.0055), (0.045, 0.0, 0.066))
    eyes = [blob((0.0032, 0.0032, 0.0032), (0.036, side * 0.011, 0.079)) for side in (-1, 1)]
    return [
        PartSpec("body", [body, tail]),
        PartSpec("head", [head]),
        PartSpec("beak", [beak], colour="orange"),
        PartSpec("eyes", eyes, colour="black"),
    ]


def build_stapler(d: Mapping[str, float]) -> list[PartSpec]:
    length, width, height = d["length"], d["width"], d["height"]
    plate_h = 0.008
    plate = shapes.rounded_box((length, width, plate_h), 0.4 * width, center_m=(0, 0, plate_h / 2))
    hinge = shapes.box(
        (0.026, 0.8 * width, 0.5 * height), (-0.5 * length + 0.015, 0, 0.25 * height + 0.002)
    )
    x_back, x_front = -0.5 * length + 0.004, 0.5 * length - 0.004
    top = shapes.hull(
        np.array(
            [
                [x, side * y, z]
                for side in (-1, 1)
                for x, y, z in (
                    (x_back, 0.46 * width, 0.42 * height),
                    (x_back, 0.46 * width, height),
                    (x_front, 0.42 * width, 0.78 * height),
                    (x_front, 0.42 * width, 0.52 * height),
                )
            ]
        )
    )
    magazine = shapes.box(
        (0.84 * length, 0.5 * width, 0.16 * height),
        (0.04 * length, 0, 0.38 * height),
    )
    return [
        PartSpec("base plate", [plate, hinge], colour="black", relative_density=2.0),
        PartSpec("arm", [top]),
        PartSpec("magazine", [magazine], colour="silver", relative_density=3.0),
    ]


def build_candle(d: Mapping[str, float]) -> list[PartSpec]:
    r, h = d["radius"], d["height"]
    body = shapes.cylinder(r, h, center_m=(0, 0, h / 2))
    wick = shapes.cylinder(0.0012, 0.011, center_m=(0, 0, h + 0.0045), sections=8)
    return [PartSpec("body", [body]), PartSpec("wick", [wick], colour="black")]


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
    # ---- held out: never trained on, for reporting only (docs/perception.md) ----
    ObjectCategory(
        name="tumbler",
        aliases=("drinking glass", "glass", "tumbler glass", "water glass", "highball glass"),
        description="tapered drinking glass without a handle, hollow",
        colours=("light blue", "white", "green", "grey", "pink", "orange"),
        nominal_mass_kg=0.25,
        friction=0.5,
        build=build_tumbler,
        dimensions_m={
            "radius": (0.036, 0.042),
            "height": (0.095, 0.12),
            "wall": (0.003, 0.004),
            "base_ratio": (0.78, 0.86),
        },
        split="held_out",
    ),
    ObjectCategory(
        name="spray bottle",
        aliases=("spray", "trigger spray", "cleaning spray", "mister", "plant mister"),
        description="trigger spray bottle: oval body, white sprayer head with trigger and nozzle",
        colours=("light blue", "blue", "green", "pink", "yellow", "orange", "purple"),
        nominal_mass_kg=0.60,
        friction=0.5,
        build=build_spray_bottle,
        dimensions_m={
            "radius": (0.04, 0.046),
            "height": (0.24, 0.28),
            "depth_ratio": (0.68, 0.8),
        },
        split="held_out",
    ),
    ObjectCategory(
        name="tape roll",
        aliases=("tape", "roll of tape", "duct tape", "masking tape", "sticky tape"),
        description="roll of tape lying flat on the table, cardboard core inside",
        colours=("silver", "grey", "black", "red", "blue", "yellow", "beige"),
        nominal_mass_kg=0.25,
        friction=0.7,
        build=build_tape_roll,
        dimensions_m={
            "radius": (0.045, 0.055),
            "width": (0.038, 0.05),
            "thickness": (0.01, 0.016),
        },
        split="held_out",
    ),
    ObjectCategory(
        name="toy car",
        aliases=("car", "model car", "race car", "little car", "toy vehicle"),
        description="toy car on four black wheels, cabin with windows",
        colours=("red", "blue", "yellow", "green", "orange", "silver", "white"),
        nominal_mass_kg=0.12,
        friction=0.6,
        build=build_toy_car,
        dimensions_m={"length": (0.1, 0.14), "width": (0.045, 0.06), "height": (0.04, 0.055)},
        split="held_out",
    ),
    ObjectCategory(
        name="kettle",
        aliases=("tea kettle", "teakettle", "stovetop kettle", "water kettle"),
        description="stovetop kettle: round body, lid with knob, handle arched over the top, spout",
        colours=("silver", "red", "white", "blue", "green", "yellow", "orange"),
        nominal_mass_kg=0.90,
        friction=0.5,
        build=build_kettle,
        dimensions_m={
            "radius": (0.075, 0.088),
            "height": (0.12, 0.15),
            "handle_height": (0.06, 0.072),
        },
        split="held_out",
    ),
    ObjectCategory(
        name="flashlight",
        aliases=("torch", "flash light", "electric torch", "pocket torch"),
        description="flashlight lying on the table: faceted barrel, wider head, lens, button",
        colours=("black", "red", "blue", "yellow", "orange", "green", "silver"),
        nominal_mass_kg=0.18,
        friction=0.6,
        build=build_flashlight,
        dimensions_m={
            "length": (0.14, 0.19),
            "barrel_radius": (0.012, 0.015),
            "head_ratio": (1.3, 1.6),
        },
        split="held_out",
    ),
    ObjectCategory(
        name="sponge",
        aliases=("kitchen sponge", "dish sponge", "scrub sponge", "scouring sponge"),
        description="kitchen sponge lying flat, dark green scouring pad on top",
        colours=("yellow", "orange", "pink", "light blue", "blue", "beige"),
        nominal_mass_kg=0.02,
        friction=1.0,
        build=build_sponge,
        dimensions_m={
            "length": (0.09, 0.11),
            "width": (0.06, 0.072),
            "height": (0.03, 0.045),
            "pad": (0.005, 0.008),
        },
        split="held_out",
    ),
    ObjectCategory(
        name="remote control",
        aliases=("remote", "tv remote", "remote controller", "television remote", "clicker"),
        description="TV remote lying flat: grey buttons on top, a red power button",
        colours=("black", "white", "silver", "navy", "dark green"),
        nominal_mass_kg=0.11,
        friction=0.7,
        build=build_remote_control,
        dimensions_m={"length": (0.16, 0.2), "width": (0.042, 0.052), "height": (0.016, 0.022)},
        split="held_out",
    ),
    # ---- validation: for tuning open-set rules, never a test result (docs/perception.md) ----
    ObjectCategory(
        name="jar",
        aliases=("jam jar", "glass jar", "mason jar", "honey jar", "jar of jam"),
        description="glass jar with shoulders and a metal screw lid",
        colours=("red", "dark red", "orange", "purple", "yellow", "brown"),
        nominal_mass_kg=0.45,
        friction=0.5,
        build=build_jar,
        dimensions_m={"radius": (0.032, 0.04), "height": (0.08, 0.11)},
        split="validation",
    ),
    ObjectCategory(
        name="rubber duck",
        aliases=("duck", "rubber ducky", "bath duck", "toy duck", "ducky"),
        description="bath duck: round body and tail, head, orange beak, black eyes",
        colours=("yellow", "pink", "light blue", "white", "light green", "red"),
        nominal_mass_kg=0.035,
        friction=0.8,
        build=build_rubber_duck,
        dimensions_m={"scale": (0.85, 1.2)},
        split="validation",
    ),
    ObjectCategory(
        name="stapler",
        aliases=("desk stapler", "paper stapler", "office stapler"),
        description="desk stapler lying along x: black base plate, hinged arm, steel magazine",
        colours=("red", "blue", "grey", "green", "white", "orange"),
        nominal_mass_kg=0.25,
        friction=0.6,
        build=build_stapler,
        dimensions_m={"length": (0.13, 0.16), "width": (0.032, 0.04), "height": (0.045, 0.06)},
        split="validation",
    ),
    ObjectCategory(
        name="candle",
        aliases=("pillar candle", "wax candle", "scented candle"),
        description="pillar candle with a black wick",
        colours=("white", "beige", "red", "yellow", "purple", "light blue", "pink"),
        nominal_mass_kg=0.33,
        friction=0.5,
        build=build_candle,
        dimensions_m={"radius": (0.03, 0.04), "height": (0.07, 0.12)},
        split="validation",
    ),
)
