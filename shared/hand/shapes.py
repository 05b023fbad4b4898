"""Primitive collision shapes of the hand: boxes, capsules, cylinders.

Every shape sits in its link's frame, axis-aligned (capsules and cylinders along the link's
z axis), so that its signed distance, surface area and uniform surface samples are a few
lines of closed-form math. The same objects write the URDF `<geometry>` elements, so the
simulator collides with exactly the shapes the surface points are sampled from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def urdf_floats(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: `center_m` (3,) and full `size_m` (3,) in the link frame."""

    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]

    def urdf_geometry(self) -> str:
        return f'<geometry><box size="{urdf_floats(self.size_m)}"/></geometry>'

    def area_m2(self) -> float:
        a, b, c = self.size_m
        return 2.0 * (a * b + b * c + c * a)

    def volume_m3(self) -> float:
        return float(np.prod(self.size_m))

    def signed_distance(self, points_link: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) metres, negative inside."""
        half = np.asarray(self.size_m) / 2.0
        q = np.abs(points_link - np.asarray(self.center_m)) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        return outside + inside

    def sample_surface(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """`count` points uniform over the six faces, (count, 3) link frame."""
        half = np.asarray(self.size_m) / 2.0
        # Face pairs normal to x, y, z have areas b*c, c*a, a*b.
        face_area = np.array([half[1] * half[2], half[2] * half[0], half[0] * half[1]])
        axis = rng.choice(3, size=count, p=face_area / face_area.sum())
        sign = rng.choice((-1.0, 1.0), size=count)
        local = rng.uniform(-1.0, 1.0, size=(count, 3)) * half
        local[np.arange(count), axis] = sign * half[axis]
        return local + np.asarray(self.center_m)


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder along the link's z axis: `center_m`, `radius_m`, full `length_m`."""

    center_m: tuple[float, float, float]
    radius_m: float
    length_m: float

    def urdf_geometry(self) -> str:
        return (
            f'<geometry><cylinder radius="{self.radius_m:.9g}" length="{self.length_m:.9g}"/>'
            "</geometry>"
        )

    def area_m2(self) -> float:
        r, h = self.radius_m, self.length_m
        return 2.0 * np.pi * r * h + 2.0 * np.pi * r * r

    def volume_m3(self) -> float:
        return float(np.pi * self.radius_m**2 * self.length_m)

    def signed_distance(self, points_link: np.ndarray) -> np.ndarray:
        local = points_link - np.asarray(self.center_m)
        radial = np.linalg.norm(local[:, :2], axis=-1) - self.radius_m
        axial = np.abs(local[:, 2]) - self.length_m / 2.0
        q = np.stack([radial, axial], axis=-1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)

    def sample_surface(self, count: int, rng: np.random.Generator) -> np.ndarray:
        r, h = self.radius_m, self.length_m
        lateral = 2.0 * np.pi * r * h
        on_side = rng.uniform(size=count) < lateral / self.area_m2()
        angle = rng.uniform(0.0, 2.0 * np.pi, size=count)
        # Discs: radius ~ sqrt(uniform) for a uniform density over the area.
        rho = np.where(on_side, r, r * np.sqrt(rng.uniform(size=count)))
        z = np.where(
            on_side, rng.uniform(-h / 2, h / 2, size=count), rng.choice((-h / 2, h / 2), count)
        )
        local = np.stack([rho * np.cos(angle), rho * np.sin(angle), z], axis=-1)
        return local + np.asarray(self.center_m)


@dataclass(frozen=True)
class Capsule:
    """A capsule along the link's z axis: a cylinder of `length_m` between the centres of
    two hemispherical caps of `radius_m` (PyBullet's `<capsule>` convention)."""

    center_m: tuple[float, float, float]
    radius_m: float
    length_m: float

    def urdf_geometry(self) -> str:
        return (
            f'<geometry><capsule radius="{self.radius_m:.9g}" length="{self.length_m:.9g}"/>'
            "</geometry>"
        )

    def area_m2(self) -> float:
        r, h = self.radius_m, self.length_m
        return 2.0 * np.pi * r * h + 4.0 * np.pi * r * r

    def volume_m3(self) -> float:
        r, h = self.radius_m, self.length_m
        return float(np.pi * r * r * h + 4.0 / 3.0 * np.pi * r**3)

    def signed_distance(self, points_link: np.ndarray) -> np.ndarray:
        local = points_link - np.asarray(self.center_m)
        z = np.clip(local[:, 2], -self.length_m / 2.0, self.length_m / 2.0)
        nearest = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)
        return np.linalg.norm(local - nearest, axis=-1) - self.radius_m

    def sample_surface(self, count: int, rng: np.random.Generator) -> np.ndarray:
        r, h = self.radius_m, self.length_m
        lateral = 2.0 * np.pi * r * h
        on_side = rng.uniform(size=count) < lateral / self.area_m2()
        angle = rng.uniform(0.0, 2.0 * np.pi, size=count)
        side = np.stack(
            [r * np.cos(angle), r * np.sin(angle), rng.uniform(-h / 2, h / 2, size=count)],
            axis=-1,
        )
        # Caps: a uniform direction on the sphere, shifted to the cap on its side.
        direction = rng.normal(size=(count, 3))
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        cap = r * direction
        cap[:, 2] += np.sign(direction[:, 2]) * h / 2.0
        local = np.where(on_side[:, None], side, cap)
        return local + np.asarray(self.center_m)


Shape = Box | Cylinder | Capsule


def solid_inertia(shape: Shape, mass_kg: float) -> tuple[float, float, float]:
    """Principal moments (ixx, iyy, izz) of a uniform solid about the shape's centre, kg m^2.

    Capsules use the cylinder formula over their full extent (caps included): close enough
    for a simulator and never singular.
    """
    if isinstance(shape, Box):
        a, b, c = shape.size_m
        return (
            mass_kg * (b * b + c * c) / 12.0,
            mass_kg * (a * a + c * c) / 12.0,
            mass_kg * (a * a + b * b) / 12.0,
        )
    r = shape.radius_m
    h = shape.length_m + (2.0 * r if isinstance(shape, Capsule) else 0.0)
    across = mass_kg * (3.0 * r * r + h * h) / 12.0
    return (across, across, mass_kg * r * r / 2.0)
