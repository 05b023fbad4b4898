"""The order the planner returns grasps in (docs/method.md).

First by final energy E, lowest first (`energy_ranked`, the paper's ranking). Then two
rules of ours, each a stable sort on one flag so each group keeps its energy order:
grasps whose palm approach rises more than `max_approach_rise` (a hand reaching up from
below) go last (`approach_ranked`), and, with the collision penalty on, so do grasps
whose pre-shape hand reaches below the table by more than `clearance_tolerance_m`
(`clearance_ranked`). `ranked` applies both as the service does.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from lensdff.planner.config import PlannerConfig
from lensdff.shared.hand.model import hand_model

if TYPE_CHECKING:
    from lensdff.planner.optimize import PlannedGrasp


def energy_ranked(grasps: list[PlannedGrasp]) -> list[PlannedGrasp]:
    """`grasps` by final energy, lowest first (a stable sort: ties keep their order)."""
    energies = np.array([grasp.energy for grasp in grasps], dtype=np.float64)
    return [grasps[i] for i in np.argsort(energies, kind="stable")]


def preshape_depth_below(grasps: list[PlannedGrasp], table_z: float) -> np.ndarray:
    """(n,) how far (m, >= 0) each grasp's pre-shape hand reaches below the table plane
    `table_z` (world z up): the deepest of its whole-hand surface points."""
    if not grasps:
        return np.zeros(0)
    model = hand_model(PlannerConfig.hand_points)
    with torch.no_grad():
        points = model.surface_points_world(
            torch.as_tensor(np.stack([g.joints_pre for g in grasps]), dtype=torch.float32),
            torch.as_tensor(np.stack([g.T_world_palm for g in grasps]), dtype=torch.float32),
        )
    return np.maximum(0.0, table_z - points[..., 2].min(dim=1).values.numpy().astype(np.float64))


def clearance_ranked(
    grasps: list[PlannedGrasp], table_z: float, tolerance_m: float
) -> list[PlannedGrasp]:
    """`grasps` with those whose pre-shape reaches more than `tolerance_m` below the table
    moved after the others (a stable sort: each group keeps its order)."""
    deep = preshape_depth_below(grasps, table_z) > tolerance_m
    return [grasps[i] for i in np.argsort(deep, kind="stable")]


def approach_rise(grasp: PlannedGrasp) -> float:
    """World z (up) component of the palm's approach axis: -1 straight down onto the
    object, 0 level, +1 reaching straight up from below."""
    return float(grasp.T_world_palm[2, 0])


def approach_ranked(grasps: list[PlannedGrasp], max_rise: float) -> list[PlannedGrasp]:
    """Energy-ranked `grasps` with those rising more than `max_rise` moved after the
    others (a stable sort on one flag: each group keeps its energy order)."""
    return sorted(grasps, key=lambda grasp: approach_rise(grasp) > max_rise)


def ranked(
    grasps: list[PlannedGrasp], config: PlannerConfig, table_z: float | None
) -> list[PlannedGrasp]:
    """Energy-ranked `grasps` in the order the service returns them: `approach_ranked`,
    then, with the collision penalty on and a table, `clearance_ranked`."""
    order = approach_ranked(grasps, config.max_approach_rise)
    if config.use_collision and table_z is not None:
        order = clearance_ranked(order, table_z, config.clearance_tolerance_m)
    return order
