"""Convex pieces that object parts are built from.

PyBullet collides a dynamic body's mesh by its convex hull, so every part is a list of
convex pieces whose union is the part: a hollow mug wall is a ring of staves, a handle a
chain of short tube segments along an arc. Each function returns watertight convex
`trimesh.Trimesh` pieces in the object frame (metres).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

DEFAULT_SECTIONS = 32  # around a full circle; a 33 mm can is then within 0.2 mm of round


def hull(points_m: np.ndarray) -> trimesh.Trimesh:
    """The convex hull of `points_m: (N, 3)` as a watertight mesh (at least a tetrahedron)."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):  # flat input: reported below
        mesh = trimesh.convex.convex_hull(points)
        degenerate = len(mesh.faces) < 4 or not mesh.is_volume or not mesh.volume > 0
    if degenerate:
        raise ValueError(f"degenerate convex piece from {len(points)} points (flat or empty)")
    return mesh


def transformed(mesh: trimesh.Trimesh, T_a_b: np.ndarray) -> trimesh.Trimesh:
    """A copy of `mesh` (in frame b) expressed in frame a."""
    out = mesh.copy()
    out.apply_transform(T_a_b)
    return out


def pose(
    translation_m: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
    euler_xyz_rad: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """A (4, 4) rigid transform from a translation and extrinsic xyz Euler angles."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", euler_xyz_rad).as_matrix()
    T[:3, 3] = translation_m
    return T


def box(
    extents_m: tuple[float, float, float],
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    euler_xyz_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> trimesh.Trimesh:
    """A box of the given full extents, centred at `center_m`, rotated about its centre."""
    return trimesh.creation.box(extents=extents_m, transform=pose(center_m, euler_xyz_rad))


def rounded_box(
    extents_m: tuple[float, float, float],
    corner_radius_m: float,
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    sections_per_corner: int = 6,
) -> trimesh.Trimesh:
    """A vertical prism with a rounded-rectangle cross-section (a meat can, a soap bar)."""
    sx, sy, sz = extents_m
    r = min(corner_radius_m, 0.5 * sx, 0.5 * sy)
    angles = np.linspace(0.0, 0.5 * np.pi, sections_per_corner)
    corners = []
    for cx, cy, start in (
        (sx / 2 - r, sy / 2 - r, 0.0),
        (-sx / 2 + r, sy / 2 - r, 0.5 * np.pi),
        (-sx / 2 + r, -sy / 2 + r, np.pi),
        (sx / 2 - r, -sy / 2 + r, 1.5 * np.pi),
    ):
        a = start + angles
        corners.append(np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1))
    ring = np.concatenate(corners)
    bottom = np.column_stack([ring, np.full(len(ring), -sz / 2)])
    top = np.column_stack([ring, np.full(len(ring), sz / 2)])
    return hull(np.concatenate([bottom, top]) + np.asarray(center_m))


def cylinder(
    radius_m: float,
    length_m: float,
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
    sections: int = DEFAULT_SECTIONS,
) -> trimesh.Trimesh:
    """A solid cylinder along `axis` through `center_m`."""
    center = np.asarray(center_m, dtype=np.float64)
    direction = np.asarray(axis, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    half = 0.5 * length_m * direction
    return trimesh.creation.cylinder(
        radius=radius_m, segment=np.stack([center - half, center + half]), sections=sections
    )


def ellipsoid(
    radii_m: tuple[float, float, float],
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    subdivisions: int = 2,
    floor_z_m: float | None = None,
) -> trimesh.Trimesh:
    """An ellipsoid; with `floor_z_m`, flattened below that height so it rests, not rolls."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    points = sphere.vertices * np.asarray(radii_m) + np.asarray(center_m)
    if floor_z_m is not None:
        points[:, 2] = np.maximum(points[:, 2], floor_z_m)
    return hull(points)


def revolved_solid(
    profile_rz_m: np.ndarray,
    sections: int = DEFAULT_SECTIONS,
    scale_xy: tuple[float, float] = (1.0, 1.0),
    center_xy_m: tuple[float, float] = (0.0, 0.0),
) -> list[trimesh.Trimesh]:
    """A solid of revolution about the z axis, one frustum piece per profile segment.

    `profile_rz_m: (M, 2)` gives (radius, z) from bottom to top with z increasing. Each
    segment between two rings is convex, so the union is faithful for any profile, convex
    or not (an apple's dimple, a bottle's neck). `scale_xy` squashes the cross-section into
    an ellipse (a mustard bottle).
    """
    profile = np.asarray(profile_rz_m, dtype=np.float64)
    angles = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    unit = np.stack([np.cos(angles) * scale_xy[0], np.sin(angles) * scale_xy[1]], axis=1)
    offset = np.array([center_xy_m[0], center_xy_m[1]])
    pieces = []
    for (r0, z0), (r1, z1) in zip(profile[:-1], profile[1:], strict=True):
        if z1 <= z0:
            raise ValueError(f"profile z must increase, got {z0} then {z1}")
        rings = []
        for r, z in ((r0, z0), (r1, z1)):
            if r <= 1e-6:
                rings.append(np.array([[offset[0], offset[1], z]]))
            else:
                rings.append(np.column_stack([offset + r * unit, np.full(sections, z)]))
        pieces.append(hull(np.concatenate(rings)))
    return pieces


def revolved_shell(
    profile_rz_m: np.ndarray,
    thickness_m: float,
    staves: int = 16,
    points_per_stave: int = 3,
    center_xy_m: tuple[float, float] = (0.0, 0.0),
) -> list[trimesh.Trimesh]:
    """A thin wall of revolution (mug wall, bowl), as staves: one per sector and segment.

    `profile_rz_m: (M, 2)` is the *outer* surface (radius, z); the inner surface lies
    `thickness_m` inwards along the profile's normal. Each stave is the hull of an outer arc
    (`points_per_stave` points) and the inner chord, which is exactly convex, so the ring of
    staves leaves the inside hollow for PyBullet.
    """
    profile = np.asarray(profile_rz_m, dtype=np.float64)
    tangents = np.gradient(profile, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    # Walking up the outer profile, the material lies to the left: rotate (dr, dz) by +90 deg.
    inward = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    inner = profile + thickness_m * inward
    inner[:, 0] = np.maximum(inner[:, 0], 1e-4)
    offset = np.array([center_xy_m[0], center_xy_m[1]])
    edges = np.linspace(0.0, 2.0 * np.pi, staves + 1)
    pieces = []
    for a0, a1 in zip(edges[:-1], edges[1:], strict=True):
        outer_angles = np.linspace(a0, a1, points_per_stave)
        outer_dirs = np.stack([np.cos(outer_angles), np.sin(outer_angles)], axis=1)
        inner_dirs = np.stack([np.cos([a0, a1]), np.sin([a0, a1])], axis=1)
        for k in range(len(profile) - 1):
            points = []
            for ring in (k, k + 1):
                r_out, z_out = profile[ring]
                r_in, z_in = inner[ring]
                points.append(
                    np.column_stack([offset + r_out * outer_dirs, [z_out] * len(outer_dirs)])
                )
                points.append(np.column_stack([offset + r_in * inner_dirs, [z_in] * 2]))
            pieces.append(hull(np.concatenate(points)))
    return pieces


def _frames_along(path_m: np.ndarray, normal_hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to the path at each point (a rotation-minimising frame)."""
    tangents = np.gradient(path_m, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    first = np.cross(tangents[0], normal_hint)
    if np.linalg.norm(first) < 1e-6:
        first = np.cross(tangents[0], [1.0, 0.0, 0.0])
    first /= np.linalg.norm(first)
    u = [first]
    for t in tangents[1:]:
        projected = u[-1] - np.dot(u[-1], t) * t
        u.append(projected / np.linalg.norm(projected))
    u_arr = np.array(u)
    v_arr = np.cross(tangents, u_arr)
    return u_arr, v_arr


def swept_tube(
    path_m: np.ndarray,
    radii_m: np.ndarray | float,
    sections: int = 12,
    squash: float = 1.0,
    floor_z_m: float | None = None,
    normal_hint: tuple[float, float, float] = (0.0, 0.0, 1.0),
    phase_rad: float = 0.0,
) -> list[trimesh.Trimesh]:
    """A tube along a polyline, one convex segment between consecutive cross-sections.

    `path_m: (M, 3)`; `radii_m` scalar or `(M,)` (a banana tapers). `squash` < 1 flattens
    the cross-section along the frame's second axis (an oval hammer handle). With
    `floor_z_m`, vertices below it are lifted onto it, giving a flat side to rest on.
    `phase_rad` turns the cross-section polygon (a faceted handle resting on a face).
    """
    path = np.asarray(path_m, dtype=np.float64)
    radii = np.broadcast_to(np.asarray(radii_m, dtype=np.float64), (len(path),))
    u, v = _frames_along(path, np.asarray(normal_hint, dtype=np.float64))
    angles = phase_rad + np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    rings = [
        path[i]
        + radii[i] * (np.outer(np.cos(angles), u[i]) + squash * np.outer(np.sin(angles), v[i]))
        for i in range(len(path))
    ]
    pieces = []
    for ring0, ring1 in zip(rings[:-1], rings[1:], strict=True):
        points = np.concatenate([ring0, ring1])
        if floor_z_m is not None:
            points[:, 2] = np.maximum(points[:, 2], floor_z_m)
        pieces.append(hull(points))
    return pieces


def swept_bar(
    path_m: np.ndarray,
    width_m: float,
    thickness_m: float,
    width_axis: tuple[float, float, float],
) -> list[trimesh.Trimesh]:
    """A bar of rectangular cross-section along a polyline (a headband, a dustpan handle).

    The cross-section's `width_m` side lies along `width_axis` (constant, perpendicular to
    the path), its `thickness_m` side perpendicular to both.
    """
    path = np.asarray(path_m, dtype=np.float64)
    w = np.asarray(width_axis, dtype=np.float64)
    w = w / np.linalg.norm(w)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    thick = np.cross(tangents, w)
    thick /= np.linalg.norm(thick, axis=1, keepdims=True)
    corners = [
        path + sw * 0.5 * width_m * w + st * 0.5 * thickness_m * thick
        for sw in (-1, 1)
        for st in (-1, 1)
    ]
    stacked = np.stack(corners, axis=1)  # (M, 4, 3)
    return [hull(np.concatenate([stacked[i], stacked[i + 1]])) for i in range(len(path) - 1)]


def arc(
    center_m: tuple[float, float, float],
    radius_m: float,
    start_rad: float,
    end_rad: float,
    count: int,
    plane: str = "xz",
) -> np.ndarray:
    """`count` points on a circular arc in an axis plane ("xz", "yz" or "xy"): (count, 3)."""
    angles = np.linspace(start_rad, end_rad, count)
    a, b = radius_m * np.cos(angles), radius_m * np.sin(angles)
    zeros = np.zeros_like(a)
    columns = {"xz": (a, zeros, b), "yz": (zeros, a, b), "xy": (a, b, zeros)}[plane]
    return np.stack(columns, axis=1) + np.asarray(center_m)


def cone_tip(
    base_radius_m: float,
    length_m: float,
    base_center_m: tuple[float, float, float],
    axis: tuple[float, float, float],
    tip_radius_m: float = 0.0005,
    sections: int = 12,
) -> trimesh.Trimesh:
    """A frustum narrowing from `base_radius_m` to a near-point (a screwdriver tip)."""
    direction = np.asarray(axis, dtype=np.float64)
    direction /= np.linalg.norm(direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(direction, helper)
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    angles = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    circle = np.outer(np.cos(angles), u) + np.outer(np.sin(angles), v)
    base = np.asarray(base_center_m, dtype=np.float64)
    return hull(
        np.concatenate(
            [base + base_radius_m * circle, base + length_m * direction + tip_radius_m * circle]
        )
    )
