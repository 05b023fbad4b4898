"""The energy terms of the grasp optimisation (paper Sec. III-D; docs/method.md), as pure
functions of tensors. For a batch of B candidate grasps, each term is (B,):

    E = E_feat + lambda_norm * E_norm [+ collision_weight * E_coll]      (`total_energy`)

- E_feat, the feature-matching term: the squared difference between the demo grasp's
  features at the hand points on the demo field and the candidate's on the test field,
  averaged over the hand points. Rank-one fields (features a_j u_d and b_j u_t) on the
  scalars only (`RankOneEnergy`); raw D-dimensional features directly (`dense_energy`)
  or on the k neighbours' inner products (`DenseNeighbours`).
- E_norm, the paper's "normal restriction" (`normal_energy`): 1 - cos of the angle between
  the palm's x-axis and its initial, normal-based direction.
- E_coll (ours, not the paper's; `collision_energy`): the whole hand's points, as
  optimised and in its pre-shape, below the table plane and within a margin of other
  scene points, squared depth in a length unit, averaged over the points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree


class RankOneEnergy:
    """E_feat (docs/method.md) of rank-one fields, mean_j |a_j u_d - b_j u_t|^2 expanded on scalars:
    mean_j (a_j^2 |u_d|^2 + b_j^2 |u_t|^2 - 2 a_j b_j <u_d, u_t>), with what does not
    depend on the candidate (a, u_d, u_t) folded once."""

    def __init__(
        self, demo_scalars: torch.Tensor, demo_direction: torch.Tensor, test_direction: torch.Tensor
    ):
        """a (M,) demo scalars, u_d, u_t (D,)."""
        a = demo_scalars
        self.demo_term = a.square() * demo_direction.dot(demo_direction)  # (M,)
        self.cross = -2.0 * demo_direction.dot(test_direction) * a  # (M,)
        self.test_square = float(test_direction.dot(test_direction))

    def __call__(self, test_scalars: torch.Tensor) -> torch.Tensor:
        """b (B, M) test scalars -> E_feat (B,)."""
        b = test_scalars
        return (self.demo_term + (self.test_square * b + self.cross) * b).mean(-1)


def dense_energy(demo_features: torch.Tensor, test_features: torch.Tensor) -> torch.Tensor:
    """demo (M, D), test (B, M, D) -> E_feat (B,) = mean_j |f_d,j - f_t,j|^2."""
    return (test_features - demo_features[None]).square().sum(-1).mean(-1)


@dataclass(frozen=True)
class DenseNeighbours:
    """The D-dimensional features of each hand point's k neighbours, reduced to what
    E_feat needs between two neighbour searches. With f_t,j = sum_i w_ji f_ji,
    |f_t,j - f_d,j|^2 = w_j^T G_j w_j - 2 w_j^T c_j + |f_d,j|^2, G_j = F_j F_j^T (k, k),
    c_j = F_j f_d,j (k,): each iteration then costs O(k^2) per hand point, not O(k D)."""

    gram: torch.Tensor  # (B, M, k, k) float64, neighbour feature inner products
    cross: torch.Tensor  # (B, M, k) float64, neighbour features . the demo's at that point
    demo_square: torch.Tensor  # (M,) float64, |f_d,j|^2

    @classmethod
    def of(cls, neighbour_features: torch.Tensor, demo_features: torch.Tensor) -> DenseNeighbours:
        """neighbour features (B, M, k, D), demo features (M, D). The products in the
        features' own precision, the quadratic form of `energy` in float64."""
        F = neighbour_features
        return cls(
            gram=(F @ F.transpose(-1, -2)).double(),
            cross=(F @ demo_features[None, :, :, None])[..., 0].double(),
            demo_square=demo_features.double().square().sum(-1),
        )

    def energy(self, weights: torch.Tensor) -> torch.Tensor:
        """weights (B, M, k) -> E_feat (B,), equal to `dense_energy` of the weighted sums."""
        w = weights.double()
        quadratic = (w[..., None, :] @ self.gram @ w[..., :, None])[..., 0, 0]
        squared = quadratic - 2.0 * (w * self.cross).sum(-1) + self.demo_square
        return squared.clamp_min(0.0).mean(-1).to(weights.dtype)


def normal_energy(T_world_palm: torch.Tensor, initial_x: torch.Tensor) -> torch.Tensor:
    """E_norm, the normal restriction: T_world_palm (B, 4, 4), initial_x (B, 3) world, the
    normal-based initial palm x-axis -> (B,) 1 - cos(palm x, initial x)."""
    return 1.0 - (T_world_palm[:, :3, 0] * initial_x).sum(-1)


def nearest_scene_points(
    hand_world: torch.Tensor,
    scene_tree: cKDTree,
    scene_points: torch.Tensor,
    search_radius_m: float,
    workers: int,
) -> torch.Tensor:
    """hand_world (B, 3, H) -> (B, 3, H) world, each hand point's nearest scene point in
    `scene_points` (S, 3) (the points of `scene_tree`), searched within `search_radius_m`;
    a point with none that near gets a stand-in 1.7 m away, out of E_coll's reach."""
    flat = hand_world.detach().transpose(1, 2).reshape(-1, 3)
    # Only neighbours that can come within the margin before the next search matter; the
    # bounded search skips the rest (found = index < S). A point outside the scene's
    # bounding box grown by the radius has none: only the others are searched (the same
    # result, most hand points are far from the other objects). The tree is on the host.
    low = scene_points.min(dim=0).values - search_radius_m
    high = scene_points.max(dim=0).values + search_radius_m
    candidates = torch.nonzero(((flat >= low) & (flat <= high)).all(dim=1))[:, 0]
    index = torch.full((len(flat),), len(scene_points), dtype=torch.int64, device=flat.device)
    if len(candidates):
        _, nearest = scene_tree.query(
            flat[candidates].cpu().numpy(),
            k=1,
            distance_upper_bound=search_radius_m,
            workers=workers,
        )
        index[candidates] = torch.from_numpy(np.asarray(nearest, dtype=np.int64)).to(flat.device)
    found = (index < len(scene_points))[:, None]
    far = flat + 1.0
    near = scene_points[index.clamp(max=len(scene_points) - 1)]
    nearest_points = torch.where(found, near, far).reshape(len(hand_world), -1, 3)
    return nearest_points.transpose(1, 2).contiguous()


def collision_energy(
    hand_world: torch.Tensor,
    table_z: float | None,
    scene_nearest: torch.Tensor | None,
    margin_m: float,
    scale_m: float,
) -> torch.Tensor:
    """E_coll: the whole hand (B, 3, H) world (world z up), as optimised and in its
    pre-shape -> (B,) mean squared depth, in units of `scale_m`, of its points below the
    table plane `table_z` and within `margin_m` of their nearest scene points
    `scene_nearest` (B, 3, H) world (`nearest_scene_points`); None: no table, no scene."""
    depth = torch.zeros(len(hand_world), hand_world.shape[-1], device=hand_world.device)
    if table_z is not None:
        depth = torch.relu(table_z - hand_world[:, 2])
    if scene_nearest is not None:
        # Summed squares rather than `norm(dim=1)`, which is slower on this strided axis;
        # the floor keeps the gradient finite on a scene point.
        # Chosen by measurement: docs/experiments/2026-12-18-planner-loop-speed.md.
        distance = ((hand_world - scene_nearest).square().sum(1) + 1e-12).sqrt()
        depth = depth + torch.relu(margin_m - distance)
    return (depth / scale_m).square().mean(-1)


def total_energy(
    e_feat: torch.Tensor,
    e_norm: torch.Tensor,
    e_collision: torch.Tensor | None,
    lambda_norm: float,
    collision_weight: float,
) -> torch.Tensor:
    """E = E_feat + lambda_norm E_norm [+ collision_weight E_coll], each (B,) -> (B,)."""
    energy = e_feat + lambda_norm * e_norm
    if e_collision is not None:
        energy = energy + collision_weight * e_collision
    return energy
