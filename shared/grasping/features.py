"""Grasp features: distilled cloud features read at hand-surface points (paper Sec. III-C).

The feature of a hand point q is the inverse-L2-distance weighted mean of the aligned
features of its k nearest cloud points (as SparseDFF):

    f(q) = sum_i w_i f_i,   w_i = (1 / (|q - x_i| + eps)) / W,   W = sum_j 1 / (|q - x_j| + eps)

With `background_distance_m` set, W also counts a *background* of zero feature, k terms
1 / (d_bg + eps) (as if k empty points sat at d_bg, so its share does not depend on k),
so that f(q) fades as q leaves the cloud: a hand point at distance d from all its
neighbours reads about d_bg / (d + d_bg) of their feature. The weights over the k
neighbours plus the background's share sum to 1. Without it (None, the paper's form) a
hand point far from the object still reads its nearest points' features at full strength,
and a cloud of near-constant features gives no pull toward the object at all.

Aligned features have rank one (docs/method.md, "Rank-one fields"): feature i is
scalars[i] * direction, so f(q) = b(q) * direction with b(q) = sum_i w_i scalars[i]. The
optimiser's hot loop works on those scalars (`FieldReader.scalars`); the D-dimensional path
(`FieldReader.features`) is for fields given as raw (N, D) features (the "no alignment"
ablation) and for a demo grasp's mean raw feature (demo retrieval).

Neighbour search: a scipy cKDTree over the cloud, queried when the caller asks
(`FieldReader.neighbours`; the optimiser refreshes every `refresh_every` iterations); the
weights are recomputed, differentiably, from the current hand points to those neighbours
at every call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from lensdff.shared.errors import BadRequestError
from lensdff.shared.hand.model import hand_model
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class FeatureConfig:
    """How hand-point features are read from a field."""

    k: int = 8  # nearest cloud points per hand point
    refresh_every: int = 10  # optimiser iterations between neighbour searches
    eps_m: float = 1e-4  # inverse-distance weights 1 / (d + eps): finite at d = 0
    # Distance of the zero-feature background term (None: no background, the paper's form).
    background_distance_m: float | None = 0.02
    # cKDTree approximate search: neighbours within (1 + search_eps) of the true k-th
    # distance are accepted; 0 is exact.
    search_eps: float = 0.0
    # Processes' cores the search may use (cKDTree `workers`; -1: all): the queries are
    # independent, so the result is the same for any count.
    search_workers: int = -1

    def __post_init__(self) -> None:
        if self.k < 1 or self.refresh_every < 1:
            raise BadRequestError(
                f"k and refresh_every must be at least 1, got {self.k}, {self.refresh_every}"
            )
        if self.eps_m <= 0 or (
            self.background_distance_m is not None and self.background_distance_m <= 0
        ):
            raise BadRequestError("eps_m and background_distance_m must be positive")


@dataclass(frozen=True, eq=False)
class FeatureField:
    """A distilled object cloud, in the world frame.

    points: (N, 3) float32 world; normals: (N, 3) float32 unit outward, or None;
    rank-one form: scalars (N,) float32 and direction (D,) float32, the aligned feature of
    point i being scalars[i] * direction; or raw features (N, D) float32 (mode `none`).
    A field may carry both forms; at least one is required.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    scalars: np.ndarray | None = None
    direction: np.ndarray | None = None
    features: np.ndarray | None = None

    def __post_init__(self) -> None:
        points = _as_float32(self.points, "points")
        if points.ndim != 2 or points.shape[1] != 3:
            raise BadRequestError(f"field points must have shape (N, 3), got {points.shape}")
        if len(points) == 0:
            raise BadRequestError("the field's cloud is empty: it needs at least one point")
        count = len(points)
        object.__setattr__(self, "points", points)
        if self.normals is not None:
            normals = _as_float32(self.normals, "normals")
            if normals.shape != points.shape:
                raise BadRequestError(
                    f"field normals have shape {normals.shape}, points {points.shape}"
                )
            object.__setattr__(self, "normals", normals)
        if (self.scalars is None) != (self.direction is None):
            raise BadRequestError("a rank-one field needs both scalars and direction")
        if self.scalars is None and self.features is None:
            raise BadRequestError("a field needs scalars + direction or raw features")
        if self.scalars is not None:
            scalars = _as_float32(self.scalars, "scalars")
            direction = _as_float32(self.direction, "direction")
            if scalars.shape != (count,):
                raise BadRequestError(
                    f"field scalars must have shape ({count},), got {scalars.shape}"
                )
            if direction.ndim != 1 or len(direction) == 0:
                raise BadRequestError(f"field direction must be (D,), got {direction.shape}")
            object.__setattr__(self, "scalars", scalars)
            object.__setattr__(self, "direction", direction)
        if self.features is not None:
            features = _as_float32(self.features, "features")
            if features.ndim != 2 or features.shape[0] != count or features.shape[1] == 0:
                raise BadRequestError(
                    f"field features must have shape ({count}, D), got {features.shape}"
                )
            if self.direction is not None and features.shape[1] != len(self.direction):
                raise BadRequestError(
                    f"field features have D={features.shape[1]} but direction "
                    f"D={len(self.direction)}"
                )
            object.__setattr__(self, "features", features)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def rank_one(self) -> bool:
        return self.scalars is not None

    @property
    def dim(self) -> int:
        """D, the feature dimension."""
        if self.direction is not None:
            return len(self.direction)
        assert self.features is not None  # __post_init__: one of the forms is given
        return int(self.features.shape[1])

    def dense_features(self) -> np.ndarray:
        """(N, D) float32 features: the raw ones if given, else scalars * direction."""
        if self.features is not None:
            return self.features
        assert self.scalars is not None and self.direction is not None  # __post_init__
        return self.scalars[:, None] * self.direction[None, :]


def _as_float32(array: np.ndarray | None, name: str) -> np.ndarray:
    value = np.asarray(array, dtype=np.float32)
    if not np.all(np.isfinite(value)):
        raise BadRequestError(f"field {name} contains NaN or infinite values")
    return value


class FieldReader:
    """One field as torch tensors plus its KD-tree; reads features at query points.

    Query points are (B, M, 3) tensors in world (B grasps, M hand points each); neighbour
    indices (B, M, k) int64 into the field's points. The tensors live on `device`; the
    KD-tree on the host (queries are copied there and their indices back).
    """

    def __init__(
        self,
        field: FeatureField,
        config: FeatureConfig = FeatureConfig(),
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ):
        self.field = field
        self.config = config
        self.k = min(config.k, field.num_points)
        self.tree = cKDTree(field.points.astype(np.float64))
        self.device = torch.device(device)
        self.points = torch.as_tensor(field.points, dtype=dtype, device=self.device)
        self.scalar_values = (
            torch.as_tensor(field.scalars, dtype=dtype, device=self.device)
            if field.rank_one
            else None
        )
        self._features: torch.Tensor | None = None
        self.dtype = dtype

    @property
    def feature_values(self) -> torch.Tensor:
        """(N, D) the field's features (built on first use from the rank-one form)."""
        if self._features is None:
            self._features = torch.as_tensor(
                self.field.dense_features(), dtype=self.dtype, device=self.device
            )
        return self._features

    def neighbours(self, query_world: torch.Tensor) -> torch.Tensor:
        """(B, M, 3) -> (B, M, k) int64, the k nearest cloud points (not differentiable)."""
        flat = query_world.detach().reshape(-1, 3).cpu().numpy().astype(np.float64)
        _, index = self.tree.query(
            flat, k=self.k, eps=self.config.search_eps, workers=self.config.search_workers
        )
        index = np.asarray(index, dtype=np.int64).reshape(*query_world.shape[:-1], self.k)
        return torch.from_numpy(index).to(self.device)

    def gather_points(self, index: torch.Tensor) -> torch.Tensor:
        """(B, M, k) indices -> (B, M, k, 3) neighbour positions."""
        return self.points.index_select(0, index.reshape(-1)).reshape(*index.shape, 3)

    def gather_scalars(self, index: torch.Tensor) -> torch.Tensor:
        """(B, M, k) indices -> (B, M, k) neighbour scalars (rank-one fields only)."""
        if self.scalar_values is None:
            raise BadRequestError("this field has no rank-one scalars; read features instead")
        return self.scalar_values.index_select(0, index.reshape(-1)).reshape(index.shape)

    def weights(self, query_world: torch.Tensor, neighbour_world: torch.Tensor) -> torch.Tensor:
        """query (B, M, 3), neighbour positions (B, M, k, 3) -> weights (B, M, k),
        differentiable in both (see `inverse_distance_weights`)."""
        return inverse_distance_weights(query_world, neighbour_world, self.config)

    def scalars(self, query_world: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """(B, M, 3) -> b (B, M): the weighted scalars; neighbours searched if not given."""
        index = self.neighbours(query_world) if index is None else index
        return weighted_scalars(
            query_world, self.gather_points(index), self.gather_scalars(index), self.config
        )

    def features(
        self, query_world: torch.Tensor, index: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, M, 3) -> (B, M, D): the weighted features; neighbours searched if not given."""
        index = self.neighbours(query_world) if index is None else index
        weight = self.weights(query_world, self.gather_points(index))
        neighbour_features = self.feature_values.index_select(0, index.reshape(-1))
        neighbour_features = neighbour_features.reshape(*index.shape, -1)
        return (weight[..., None] * neighbour_features).sum(-2)


def inverse_distance_weights(
    query_world: torch.Tensor, neighbour_world: torch.Tensor, config: FeatureConfig
) -> torch.Tensor:
    """query (B, M, 3), neighbours (B, M, k, 3) -> (B, M, k) normalised inverse-distance
    weights, differentiable in both. They sum to 1 over k without a background; with one,
    the k weights plus the background's share (`background_weight`) sum to 1."""
    squared = (query_world[..., None, :] - neighbour_world).square().sum(-1)
    # sqrt of a floor: the distance's gradient stays finite when q sits on a cloud point.
    inverse = 1.0 / (torch.sqrt(squared + 1e-12) + config.eps_m)
    total = inverse.sum(-1, keepdim=True)
    total = total + background_inverse(config, inverse.shape[-1])
    return inverse / total


def background_inverse(config: FeatureConfig, k: int) -> float:
    """The background's unnormalised weight: k / (d_bg + eps), or 0 without one."""
    if config.background_distance_m is None:
        return 0.0
    return k / (config.background_distance_m + config.eps_m)


class _WeightedScalars(torch.autograd.Function):
    """b = sum_i s_i w~_i / (sum_i w~_i + bg), w~_i = 1 / (|q - x_i| + eps), with its
    gradient in q written out: db/dq = sum_i (b - s_i) / W * w~_i^2 / d_i (q - x_i).
    One fused backward instead of autograd's dozen ops, and coordinates kept in planes
    (query (3, B, M), neighbours (3, B, M, k): no reductions over a length-3 axis): this
    is the optimiser's hot loop."""

    @staticmethod
    def forward(ctx, query_planes, neighbour_planes, neighbour_scalars, eps_m, background):  # noqa: ANN001
        diff = query_planes[..., None] - neighbour_planes  # (3, B, M, k)
        squared = diff * diff
        distance = torch.sqrt(squared[0] + squared[1] + squared[2] + 1e-12)  # (B, M, k)
        inverse = 1.0 / (distance + eps_m)
        total = inverse.sum(-1) + background  # (B, M)
        value = (inverse * neighbour_scalars).sum(-1) / total
        ctx.save_for_backward(diff, distance, inverse, neighbour_scalars, value, total)
        return value

    @staticmethod
    def backward(ctx, grad_value):  # noqa: ANN001
        diff, distance, inverse, scalars, value, total = ctx.saved_tensors
        coefficient = (grad_value / total)[..., None] * (value[..., None] - scalars)
        coefficient = coefficient * inverse * inverse / distance  # (B, M, k)
        grad_query = (coefficient * diff).sum(-1)  # (3, B, M)
        return grad_query, None, None, None, None


def neighbour_planes(neighbour_world: torch.Tensor) -> torch.Tensor:
    """(B, M, k, 3) neighbour positions -> (3, B, M, k) contiguous, for `weighted_scalars`."""
    return neighbour_world.permute(3, 0, 1, 2).contiguous()


def weighted_scalars(
    query_world: torch.Tensor,
    neighbour_world: torch.Tensor,
    neighbour_scalars: torch.Tensor,
    config: FeatureConfig,
) -> torch.Tensor:
    """Rank-one path: query (B, M, 3), neighbours (B, M, k, 3), their scalars (B, M, k)
    -> b (B, M), differentiable in the query points only (the neighbours are data)."""
    return weighted_scalars_planes(
        query_world.permute(2, 0, 1), neighbour_planes(neighbour_world), neighbour_scalars, config
    )


def weighted_scalars_planes(
    query_planes: torch.Tensor,
    planes: torch.Tensor,
    neighbour_scalars: torch.Tensor,
    config: FeatureConfig,
) -> torch.Tensor:
    """`weighted_scalars` with the coordinates as planes: query (3, B, M) (any strides),
    neighbours as `neighbour_planes` (3, B, M, k), what the optimiser caches between
    neighbour searches; their scalars (B, M, k) -> b (B, M)."""
    background = background_inverse(config, neighbour_scalars.shape[-1])
    return _WeightedScalars.apply(
        query_planes, planes, neighbour_scalars.contiguous(), config.eps_m, background
    )


def background_weight(weights: torch.Tensor) -> torch.Tensor:
    """(B, M, k) weights -> (B, M) the background's share, 1 - sum of the k weights."""
    return 1.0 - weights.sum(-1)


# ---- one-shot reads (numpy in, numpy out) ---------------------------------------------
def _query_tensor(points_world: np.ndarray) -> torch.Tensor:
    query = np.asarray(points_world, dtype=np.float32)
    if query.ndim < 2 or query.shape[-1] != 3:
        raise BadRequestError(f"query points must have shape (..., M, 3), got {query.shape}")
    return torch.from_numpy(query.reshape(-1, query.shape[-2], 3).copy())


def hand_point_scalars(
    field: FeatureField, points_world: np.ndarray, config: FeatureConfig = FeatureConfig()
) -> np.ndarray:
    """Rank-one path: query points (..., M, 3) world -> weighted scalars (..., M) float32."""
    points_world = np.asarray(points_world)
    with torch.no_grad():
        values = FieldReader(field, config).scalars(_query_tensor(points_world))
    return values.numpy().reshape(points_world.shape[:-1])


def hand_point_features(
    field: FeatureField, points_world: np.ndarray, config: FeatureConfig = FeatureConfig()
) -> np.ndarray:
    """D-dimensional path: query points (..., M, 3) world -> features (..., M, D) float32."""
    points_world = np.asarray(points_world)
    with torch.no_grad():
        values = FieldReader(field, config).features(_query_tensor(points_world))
    return values.numpy().reshape(*points_world.shape[:-1], -1)


def grasp_points_world(
    T_world_palm: np.ndarray, joints: np.ndarray, num_points: int = 512
) -> np.ndarray:
    """A grasp's hand-surface points: T_world_palm (4, 4) or (B, 4, 4), joints (15,) or
    (B, 15) rad -> (M, 3) or (B, M, 3) float32 world."""
    T = np.asarray(T_world_palm, dtype=np.float32)
    joints = np.asarray(joints, dtype=np.float32)
    if T.shape[-2:] != (4, 4) or joints.shape[-1] != 15 or T.shape[:-2] != joints.shape[:-1]:
        raise BadRequestError(
            f"a grasp needs T_world_palm (..., 4, 4) and joints (..., 15) with the same "
            f"batch shape, got {T.shape} and {joints.shape}"
        )
    single = T.ndim == 2
    with torch.no_grad():
        points = hand_model(num_points).surface_points_world(
            torch.from_numpy(joints.reshape(-1, 15)), torch.from_numpy(T.reshape(-1, 4, 4))
        )
    points_np = points.numpy()
    return points_np[0] if single else points_np


def mean_grasp_feature(
    field: FeatureField,
    T_world_palm: np.ndarray,
    joints: np.ndarray,
    config: FeatureConfig = FeatureConfig(),
    num_points: int = 512,
) -> np.ndarray:
    """A grasp's mean feature over its hand points, (D,) float32: what demo retrieval
    compares with the test prompt's language feature (use a field of raw features)."""
    points = grasp_points_world(T_world_palm, joints, num_points)
    return hand_point_features(field, points, config).reshape(-1, field.dim).mean(axis=0)
