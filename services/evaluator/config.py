"""The evaluator's grasp-trial protocol and its settings (docs/evaluation.md).

Close to MultiGripperGrasp (and the paper's Isaac Sim pipeline): the object is pinned and
gravity is off while the fingers close; gravity comes on once enough contacts are made
(or closing ends); the grasp counts as held for as long as the object stays with the hand.

`TrialProtocol` holds every protocol constant; `EvaluatorSettings` reads the overrides
`LENSDFF_EVAL_<FIELD>` of all of them but `buckets_s`, and `LENSDFF_EVAL_WORKERS`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields

from lensdff.shared.settings import Settings
from pydantic import Field
from pydantic_settings import SettingsConfigDict


@dataclass(frozen=True)
class TrialProtocol:
    time_step_s: float = 1.0 / 240.0  # MultiGripperGrasp's 240 Hz
    solver_iterations: int = 100
    # The solver stops early once every constraint's velocity error is below this.
    solver_residual_threshold_m_s: float = 1e-7
    gravity_m_s2: float = 9.81
    # Closing: position control from the pre-shape to the target joints.
    close_duration_s: float = 1.0
    # The joint targets ramp from the pre-shape to the target over this part of it.
    close_ramp_fraction: float = 0.8
    joint_force_scale: float = 1.0  # times the hand's per-joint effort limits
    # Gravity comes on once the target has this many hand contacts (or closing ends).
    contact_threshold: int = 3
    hold_duration_s: float = 3.0
    # The object has left the hand once it moved this far from its pose in the hand.
    drop_distance_m: float = 0.05
    # Pre-grasp penetration: deeper than this into the table or another object is flagged.
    penetration_tolerance_m: float = 0.005
    # Pre-grasp overlap with the target itself deeper than this is flagged as
    # `target_penetration` (the trial still runs; see docs/evaluation.md).
    target_penetration_tolerance_m: float = 0.01
    # Grasp joints this far past the hand's limits are still accepted (float and solver
    # slack in a planner's output); further out the request is refused.
    joint_limit_tolerance_rad: float = 1e-3
    # Gravity onset: each support goes this far below the table and this far from the
    # next one, so that nothing touches anything there.
    away_depth_m: float = 100.0
    away_spacing_m: float = 10.0
    # Buckets reported, as in the paper: held longer than 0, 1, 2, 3 s.
    buckets_s: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0)


# The defaults of the settings below; the constants live in `TrialProtocol` alone.
_PROTOCOL = TrialProtocol()
# Protocol fields without a variable: the buckets are the paper's, not a setting.
FIXED_PROTOCOL_FIELDS = frozenset({"buckets_s"})


def _default_workers() -> int:
    return os.cpu_count() or 1


class EvaluatorSettings(Settings):
    """The evaluator process's settings: `LENSDFF_EVAL_WORKERS` and one
    `LENSDFF_EVAL_<FIELD>` per `TrialProtocol` field (but `buckets_s`)."""

    # Merged with `Settings.model_config` (pydantic merges a parent's config).
    model_config = SettingsConfigDict(env_prefix="LENSDFF_EVAL_")

    workers: int = Field(default_factory=_default_workers, ge=1)  # trial worker processes
    time_step_s: float = Field(_PROTOCOL.time_step_s, gt=0)
    solver_iterations: int = Field(_PROTOCOL.solver_iterations, ge=1)
    solver_residual_threshold_m_s: float = Field(_PROTOCOL.solver_residual_threshold_m_s, ge=0)
    gravity_m_s2: float = Field(_PROTOCOL.gravity_m_s2, gt=0)
    close_duration_s: float = Field(_PROTOCOL.close_duration_s, ge=0)
    close_ramp_fraction: float = Field(_PROTOCOL.close_ramp_fraction, gt=0, le=1)
    joint_force_scale: float = Field(_PROTOCOL.joint_force_scale, ge=0)
    contact_threshold: int = Field(_PROTOCOL.contact_threshold, ge=0)
    hold_duration_s: float = Field(_PROTOCOL.hold_duration_s, ge=0)
    drop_distance_m: float = Field(_PROTOCOL.drop_distance_m, ge=0)
    penetration_tolerance_m: float = Field(_PROTOCOL.penetration_tolerance_m, ge=0)
    target_penetration_tolerance_m: float = Field(_PROTOCOL.target_penetration_tolerance_m, ge=0)
    joint_limit_tolerance_rad: float = Field(_PROTOCOL.joint_limit_tolerance_rad, ge=0)
    away_depth_m: float = Field(_PROTOCOL.away_depth_m, gt=0)
    away_spacing_m: float = Field(_PROTOCOL.away_spacing_m, gt=0)

    @property
    def protocol(self) -> TrialProtocol:
        """The trial protocol with these settings' overrides."""
        overrides = {
            item.name: getattr(self, item.name)
            for item in fields(TrialProtocol)
            if item.name not in FIXED_PROTOCOL_FIELDS
        }
        return TrialProtocol(**overrides)
