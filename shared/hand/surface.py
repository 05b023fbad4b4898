"""Hand surface points: where the grasp features are read (paper Sec. III, after SparseDFF).

DexGraspNet-style: sample many points on every link's collision shapes with a density
uniform over area (so each link gets points in proportion to its surface area), drop the
candidates buried inside another shape (joint caps inside the neighbouring link, the
knuckle posts' ends inside the palm), then keep `num_points` of them by farthest-point
sampling, which spreads them evenly over the hand. FPS runs on the open hand (all joints
zero) in the hand base frame. The result is fixed in the link frames and deterministic for
a seed; `model.HandModel` poses it with the forward kinematics.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numpy as np
import torch
from lensdff.shared.hand.kinematics import HandKinematics
from lensdff.shared.hand.params import NUM_HAND_JOINTS
from lensdff.shared.hand.shapes import Shape
from lensdff.shared.hand.structure import LINKS

logger = logging.getLogger(__name__)

DEFAULT_NUM_POINTS = 512
OVERSAMPLE = 20  # candidates per kept point before FPS
BURIED_TOLERANCE_M = 1e-6  # a candidate this far inside another shape is not on the surface


@dataclass(frozen=True)
class SurfacePoints:
    """Points on the hand's surface, each fixed in the frame of the link it lies on."""

    points_link: np.ndarray  # (N, 3) float64, metres, in the frame of link `link_index[i]`
    link_index: np.ndarray  # (N,) int64, index into params.LINK_NAMES
    shape_index: np.ndarray  # (N,) int64, index into that link's `LinkSpec.shapes`


def all_shapes() -> list[tuple[int, int, Shape]]:
    """Every collision shape as (link index, shape index within the link, shape)."""
    return [
        (link_index, shape_index, shape)
        for link_index, link in enumerate(LINKS)
        for shape_index, shape in enumerate(link.shapes)
    ]


def farthest_point_sampling(points: np.ndarray, count: int, start_index: int = 0) -> np.ndarray:
    """Indices (count,) of `count` of the (M, 3) `points`, each next one the farthest from
    those already chosen (greedy; starts at `start_index`)."""
    if count > len(points):
        raise ValueError(f"cannot choose {count} points out of {len(points)}")
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start_index
    nearest = np.sum((points - points[start_index]) ** 2, axis=-1)
    for i in range(1, count):
        chosen[i] = int(np.argmax(nearest))
        nearest = np.minimum(nearest, np.sum((points - points[chosen[i]]) ** 2, axis=-1))
    return chosen


def _open_hand_link_transforms() -> np.ndarray:
    """(L, 4, 4) T_base_link with every joint at zero."""
    zeros = torch.zeros(1, NUM_HAND_JOINTS, dtype=torch.float64)
    return HandKinematics(torch.float64)(zeros)[0].numpy()


@functools.lru_cache(maxsize=8)
def sample_surface_points(
    num_points: int = DEFAULT_NUM_POINTS, seed: int = 0, oversample: int = OVERSAMPLE
) -> SurfacePoints:
    """`num_points` points spread over the hand's surface (see the module docstring).

    Cached: the same arguments return the same (read-only) arrays.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be at least 1, got {num_points}")
    rng = np.random.default_rng(seed)
    shapes = all_shapes()
    areas = np.array([shape.area_m2() for _, _, shape in shapes])
    per_shape = rng.multinomial(oversample * num_points, areas / areas.sum())
    T_base_link = _open_hand_link_transforms()

    candidates_link, candidates_base, link_of, shape_of, owner = [], [], [], [], []
    for k, ((link_index, shape_index, shape), count) in enumerate(
        zip(shapes, per_shape, strict=True)
    ):
        local = shape.sample_surface(int(count), rng)
        transform = T_base_link[link_index]
        candidates_link.append(local)
        candidates_base.append(local @ transform[:3, :3].T + transform[:3, 3])
        link_of.append(np.full(len(local), link_index))
        shape_of.append(np.full(len(local), shape_index))
        owner.append(np.full(len(local), k))
    points_link = np.concatenate(candidates_link)
    points_base = np.concatenate(candidates_base)
    link_index_all = np.concatenate(link_of)
    shape_index_all = np.concatenate(shape_of)
    owner_all = np.concatenate(owner)

    exposed = np.ones(len(points_base), dtype=bool)
    for k, (link_index, _, shape) in enumerate(shapes):
        transform = T_base_link[link_index]
        in_link = (points_base - transform[:3, 3]) @ transform[:3, :3]
        buried = shape.signed_distance(in_link) < -BURIED_TOLERANCE_M
        exposed &= ~(buried & (owner_all != k))
    kept = np.flatnonzero(exposed)
    if len(kept) < num_points:
        raise ValueError(
            f"only {len(kept)} exposed candidates for {num_points} points; raise `oversample`"
        )
    start = int(rng.integers(len(kept)))
    chosen = kept[farthest_point_sampling(points_base[kept], num_points, start)]
    chosen = chosen[np.argsort(link_index_all[chosen], kind="stable")]  # grouped by link
    logger.debug(
        "sampled %d surface points from %d exposed of %d candidates",
        num_points,
        len(kept),
        len(points_base),
    )
    result = SurfacePoints(
        points_link=points_link[chosen],
        link_index=link_index_all[chosen].astype(np.int64),
        shape_index=shape_index_all[chosen].astype(np.int64),
    )
    for array in (result.points_link, result.link_index, result.shape_index):
        array.setflags(write=False)
    return result


def pose_points(
    rotation_base_link: torch.Tensor,
    position_base_link: torch.Tensor,
    points_link: torch.Tensor,
    link_index: torch.Tensor,
) -> torch.Tensor:
    """R (B, L, 3, 3), p (B, L, 3), points (N, 3) in their links, link_index (N,)
    -> points in the base frame (B, N, 3)."""
    # index_select (a gather whose backward is one index_add) is several times faster here
    # than advanced indexing, and the broadcast multiply-sum beats a batch of 3x3 matmuls.
    rotation = rotation_base_link.index_select(1, link_index)  # (B, N, 3, 3)
    position = position_base_link.index_select(1, link_index)  # (B, N, 3)
    return (rotation * points_link[None, :, None, :]).sum(-1) + position
