"""Every constant of the simulated world, in one place.

The scene builder, the PyBullet loader, the camera and the docs all read these tables;
nothing else in `lensdff.shared.sim` writes a number that belongs here.

World frame: the table frame of `lensdff.shared.messages` (z up, metres). The table top is
the plane z = `TABLE.top_z_m` = 0, centred on the world origin; the robot stands on the
-x side of the table, so "the front view" looks along +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TableConfig:
    """A static box; objects rest on its top face."""

    top_z_m: float = 0.0  # world z of the table top: the world frame *is* the table frame
    size_x_m: float = 1.2
    size_y_m: float = 1.0
    thickness_m: float = 0.05
    # Bullet multiplies the two bodies' friction coefficients at a contact, so 1.0 here
    # makes each object's own coefficient the one that acts against the table.
    friction: float = 1.0
    colour_rgb: tuple[int, int, int] = (196, 170, 132)  # light wood
    name: str = "table"  # reserved: no object may be called this


@dataclass(frozen=True)
class PhysicsConfig:
    """What `build_world` sets on a client; the evaluator may override after building."""

    gravity_m_s2: float = 9.81
    time_step_s: float = 1.0 / 240.0  # PyBullet's default and MultiGripperGrasp's rate
    solver_iterations: int = 50
    rolling_friction: float = 1e-4  # a little, so fruit stops instead of creeping forever
    spinning_friction: float = 1e-4
    restitution: float = 0.0


@dataclass(frozen=True)
class PlacementConfig:
    """Where `make_scene` puts objects and how it lets them settle."""

    region_half_x_m: float = 0.22  # objects' footprints stay inside this rectangle
    region_half_y_m: float = 0.26
    gap_m: float = 0.015  # least clearance between two footprints when dropped
    drop_height_m: float = 0.003  # the base starts this far above the table
    max_tries_per_object: int = 200
    max_layouts: int = 20  # fresh layouts tried before `SceneError`
    settle_max_s: float = 4.0
    settle_check_every_s: float = 0.1
    settle_quiet_s: float = 0.3  # all objects below the speeds below for this long
    settle_linear_speed_m_s: float = 0.004
    settle_angular_speed_rad_s: float = 0.05
    # A settled object whose base left the table region this far is a failed layout.
    off_table_margin_m: float = 0.02
    max_objects: int = 6


@dataclass(frozen=True)
class CameraConfig:
    """A RealSense D435 colour stream at 640x480 (the wrist camera of the paper's setup).

    Other resolutions scale the focal lengths and principal point with the width and height,
    so the field of view stays the same (`CameraIntrinsics.d435`).
    """

    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float = 320.0
    cy: float = 240.0
    near_m: float = 0.01  # the renderer's clip planes (not the sensor's range: see noise)
    far_m: float = 3.0


@dataclass(frozen=True)
class LightingConfig:
    """TinyRenderer lighting: a key light from above the robot's shoulder."""

    direction: tuple[float, float, float] = (-0.4, -0.3, 1.0)  # towards the light
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.55
    diffuse: float = 0.55
    specular: float = 0.05
    shadow: bool = False  # shadows double the render time and do not help segmentation


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Defaults of the optional depth-noise model (`camera.DepthNoise`).

    Axial noise follows Nguyen, Izadi and Lovell (3DIMPACT 2012):
    sigma_z(z) = a + b (z - z0)^2, measured for a structured-light sensor; a D435 at short
    range is of the same order (about 2 mm at 0.5 m). Pixels at depth discontinuities lose
    their return with some probability (stereo matching fails at occluding edges), a few
    lose it at random, and returns outside the sensor's range are dropped. Depth is
    quantised to the sensor's depth unit.
    """

    axial_base_m: float = 0.0012
    axial_quadratic_per_m: float = 0.0019
    axial_reference_z_m: float = 0.4
    edge_jump_m: float = 0.02  # a neighbour this much farther marks an occluding edge
    edge_dropout_probability: float = 0.6
    random_dropout_probability: float = 0.003
    min_range_m: float = 0.11  # D435 minimum depth at 640x480
    max_range_m: float = 3.0
    quantisation_m: float = 0.001


@dataclass(frozen=True)
class ViewConfig:
    """The viewpoint sets (`camera.demo_views`, `camera.test_views`).

    Demo views: `n` cameras evenly spaced in azimuth around the target, like the paper's
    four sparse demo views. Test views: the single wrist view first, from the robot's side
    (-x, azimuth 180 deg), then the fallbacks in the order the protocol takes them.
    Azimuth is measured in the world xy plane from +x; elevation upwards from the table.
    """

    demo_elevation_deg: float = 40.0
    demo_first_azimuth_deg: float = 45.0
    demo_min_distance_m: float = 0.35
    test_views_deg: tuple[tuple[float, float], ...] = (  # (azimuth, elevation)
        (180.0, 55.0),
        (135.0, 50.0),
        (225.0, 50.0),
        (180.0, 80.0),
        (90.0, 45.0),
        (270.0, 45.0),
    )
    test_min_distance_m: float = 0.45
    # The object's bounding sphere fills at most this fraction of the smaller half-FOV.
    fill_fraction: float = 0.75


TABLE = TableConfig()
PHYSICS = PhysicsConfig()
PLACEMENT = PlacementConfig()
CAMERA = CameraConfig()
LIGHTING = LightingConfig()
DEPTH_NOISE = DepthNoiseConfig()
VIEWS = ViewConfig()

# Environment variable with extra object catalogues (folders or .toml files, separated by
# os.pathsep) that `default_library()` loads, so every process of a stack knows the same
# user objects.
CATALOGUES_ENV = "LENSDFF_OBJECT_CATALOGUES"
CATALOGUE_FILENAME = "catalogue.toml"  # looked for when a catalogue path is a folder

# Limits a user mesh must meet after scaling (metres): catches millimetre/metre mix-ups.
MESH_MIN_EXTENT_M = 0.005
MESH_MAX_EXTENT_M = 1.0
MESH_MIN_VOLUME_M3 = 1e-9

# Where user meshes' convex decompositions (V-HACD output) are cached.
CACHE_ENV = "LENSDFF_SIM_CACHE"
DEFAULT_CACHE_DIR = "~/.cache/lensdff/sim"

# PyBullet V-HACD settings for user meshes that are not convex (its defaults, spelt out).
VHACD_PARAMETERS: dict[str, int | float] = {
    "resolution": 100000,
    "concavity": 0.0025,
    "maxNumVerticesPerCH": 64,
    "minVolumePerCH": 0.0001,
}

# A mesh whose volume is within this fraction of its convex hull's counts as convex.
CONVEX_VOLUME_TOLERANCE = 0.03

# Keys of the PyBullet user data that tag every body this package creates.
USER_DATA_OBJECT_NAME = "lensdff.object_name"
USER_DATA_CATEGORY = "lensdff.category"
USER_DATA_PART = "lensdff.part"

DEG = math.pi / 180.0
