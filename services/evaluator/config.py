"""The evaluator's grasp-trial protocol: every constant in one place (docs/evaluation.md).

Close to MultiGripperGrasp (and the paper's Isaac Sim pipeline): the object is pinned and
gravity is off while the fingers close; gravity comes on once enough contacts are made
(or closing ends); the grasp counts as held for as long as the object stays with the hand.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields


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


@dataclass(frozen=True)
class EvaluatorConfig:
    workers: int = 1  # trial worker processes
    protocol: TrialProtocol = TrialProtocol()

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> EvaluatorConfig:
        env = dict(os.environ) if env is None else env
        overrides = {}
        for item in fields(TrialProtocol):
            name = f"LENSDFF_EVAL_{item.name.upper()}"
            if name in env and item.name != "buckets_s":
                overrides[item.name] = type(getattr(TrialProtocol(), item.name))(env[name])
        return cls(
            workers=int(env.get("LENSDFF_EVAL_WORKERS", os.cpu_count() or 1)),
            protocol=TrialProtocol(**overrides),
        )
