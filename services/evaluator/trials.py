"""One simulated grasp trial in PyBullet (the protocol is `config.TrialProtocol`).

1. Build the scene (table + objects) and place the hand: palm at `T_world_palm`, fingers in
   the pre-shape. Check the pre-grasp for penetration of the table or other objects.
2. Pin the target and switch gravity off; close the fingers toward the target joints
   (position control, each joint at its effort limit) until the target has
   `contact_threshold` hand links in contact or closing time runs out.
3. Remove every support (table, other objects), unpin the target, switch gravity on, keep
   driving the fingers; the object is held until it has moved `drop_distance_m` from its
   pose in the hand frame, for at most `hold_duration_s`.

`held_s` is the time held beyond what a free fall over `drop_distance_m` takes, so an
object the hand does not touch scores 0 s.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet
from lensdff.evaluator.config import TrialProtocol
from lensdff.shared.hand.pybullet_hand import (
    PybulletHand,
    base_pose,
    drive_joints,
    load_hand,
    reset_joints,
    set_palm_pose,
)
from lensdff.shared.messages import Grasp, GraspResult, Scene
from lensdff.shared.sim.bullet import object_pose
from lensdff.shared.sim.objects import ObjectLibrary
from lensdff.shared.sim.scene import SceneError, build_world


def free_fall_s(distance_m: float, gravity_m_s2: float) -> float:
    return math.sqrt(2.0 * distance_m / gravity_m_s2)


def buckets(held_s: float, protocol: TrialProtocol) -> dict[str, bool]:
    """The paper's "held > t s" buckets; the last (the full hold) counts as held >= t."""
    return {
        f"{t:g}": held_s >= t if t >= protocol.hold_duration_s else held_s > t
        for t in protocol.buckets_s
    }


def _contact_links(hand: PybulletHand, body_id: int) -> set[int]:
    contacts = pybullet.getContactPoints(
        bodyA=hand.body_id, bodyB=body_id, physicsClientId=hand.client_id
    )
    return {contact[3] for contact in contacts}


def _penetrates(hand: PybulletHand, body_ids: list[int], tolerance_m: float) -> bool:
    for body_id in body_ids:
        closest = pybullet.getClosestPoints(
            hand.body_id, body_id, distance=0.0, physicsClientId=hand.client_id
        )
        if any(point[8] < -tolerance_m for point in closest):
            return True
    return False


def run_trial(
    scene: Scene,
    target: str,
    grasp: Grasp,
    protocol: TrialProtocol,
    client_id: int,
    library: ObjectLibrary | None = None,
) -> GraspResult:
    """Simulate one grasp in client `client_id` (which is reset first)."""
    world = build_world(scene, client_id, library=library)
    if target not in world.objects:
        raise SceneError(
            f"target {target!r} is not in scene {scene.scene_id!r}; "
            f"it has {', '.join(world.objects) or 'no objects'}"
        )
    pybullet.setTimeStep(protocol.time_step_s, physicsClientId=client_id)
    pybullet.setPhysicsEngineParameter(
        numSolverIterations=protocol.solver_iterations,
        deterministicOverlappingPairs=1,
        physicsClientId=client_id,
    )
    pybullet.setGravity(0.0, 0.0, 0.0, physicsClientId=client_id)
    hand = load_hand(client_id, fixed_base=True)
    set_palm_pose(hand, grasp.T_world_palm)
    reset_joints(hand, grasp.joints_pre_rad)
    drive_joints(hand, grasp.joints_pre_rad, protocol.joint_force_scale)

    target_body = world.objects[target].body_id
    supports = [world.table_body_id] + [
        loaded.body_id for name, loaded in world.objects.items() if name != target
    ]
    pybullet.performCollisionDetection(physicsClientId=client_id)
    penetration = _penetrates(hand, supports, protocol.penetration_tolerance_m)

    # Closing: the target is pinned where it rests and nothing falls.
    position, orientation = pybullet.getBasePositionAndOrientation(
        target_body, physicsClientId=client_id
    )
    pin = pybullet.createConstraint(
        target_body,
        -1,
        -1,
        -1,
        pybullet.JOINT_FIXED,
        [0, 0, 0],
        [0, 0, 0],
        childFramePosition=position,
        childFrameOrientation=orientation,
        physicsClientId=client_id,
    )
    close_steps = max(1, round(protocol.close_duration_s / protocol.time_step_s))
    pre = np.asarray(grasp.joints_pre_rad)
    goal = np.asarray(grasp.joints_target_rad)
    contacts = 0
    for step in range(close_steps):
        # Targets ramp from pre-shape to goal over the first 80 % of the closing time.
        alpha = min(1.0, (step + 1) / (0.8 * close_steps))
        drive_joints(hand, pre + alpha * (goal - pre), protocol.joint_force_scale)
        pybullet.stepSimulation(physicsClientId=client_id)
        contacts = len(_contact_links(hand, target_body))
        if contacts >= protocol.contact_threshold and alpha >= 1.0:
            break

    # Gravity onset: only the hand can hold the object now.
    for body_id in supports:
        pybullet.removeBody(body_id, physicsClientId=client_id)
    pybullet.removeConstraint(pin, physicsClientId=client_id)
    pybullet.setGravity(0.0, 0.0, -protocol.gravity_m_s2, physicsClientId=client_id)
    T_hand_object = np.linalg.inv(base_pose(hand)) @ object_pose(world.objects[target])
    hold_steps = round(protocol.hold_duration_s / protocol.time_step_s)
    dropped_after_s = protocol.hold_duration_s
    for step in range(hold_steps):
        drive_joints(hand, goal, protocol.joint_force_scale)
        pybullet.stepSimulation(physicsClientId=client_id)
        T_now = np.linalg.inv(base_pose(hand)) @ object_pose(world.objects[target])
        if np.linalg.norm(T_now[:3, 3] - T_hand_object[:3, 3]) > protocol.drop_distance_m:
            dropped_after_s = (step + 1) * protocol.time_step_s
            break
    if dropped_after_s >= protocol.hold_duration_s:
        held_s = protocol.hold_duration_s
    else:
        fall_s = free_fall_s(protocol.drop_distance_m, protocol.gravity_m_s2)
        held_s = max(0.0, dropped_after_s - fall_s - 2 * protocol.time_step_s)
    return GraspResult(
        held_s=held_s,
        held_over_s=buckets(held_s, protocol),
        contacts_at_gravity=contacts,
        pregrasp_penetration=penetration,
    )
