"""One simulated grasp trial in PyBullet (the protocol is `config.TrialProtocol`).

1. Restore the scene's world (table + objects, and the hand) to its state as built, and
   place the hand: palm at `T_world_palm`, fingers in the pre-shape. Check the pre-grasp
   for penetration of the table or other objects.
2. Pin the target and switch gravity off; close the fingers toward the target joints
   (position control, each joint at its effort limit) until the target has
   `contact_threshold` hand links in contact or closing time runs out.
3. Take away every support (table, other objects), unpin the target, switch gravity on,
   keep driving the fingers; the object is held until it has moved `drop_distance_m` from
   its pose in the hand frame, for at most `hold_duration_s`.

`held_s` is the time held beyond what a free fall over `drop_distance_m` takes, so an
object the hand does not touch scores 0 s.

Every simulation step first checks the deadline of the request being served
(`lensdff.shared.deadline.check_deadline`; no deadline outside a request): a trial past it
stops with the typed `timeout` instead of simulating for nobody.

Building a world (the objects' meshes, the hand's URDF) is a large part of a missed
trial, so a `WorldCache` can build each scene once, in its own client, with the hand
loaded, and save that state (`saveState`); every trial starts with `restoreState`. The
service still builds a fresh cache per trial (`workers.trial_job`). Supports are taken
away by moving them far out of reach rather than removing the bodies, so the saved state
stays valid. Chosen by measurement: docs/experiments/2026-12-13-evaluator-trial-worlds.md.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import pybullet
from lensdff.evaluator.config import TrialProtocol
from lensdff.shared.deadline import check_deadline
from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_UPPER_RAD
from lensdff.shared.hand.pybullet_hand import (
    PybulletHand,
    drive_joints,
    load_hand,
    read_joints,
    reset_joints,
    set_palm_pose,
)
from lensdff.shared.messages import Grasp, GraspResult, Scene
from lensdff.shared.sim.bullet import LoadedObject
from lensdff.shared.sim.objects import ObjectLibrary
from lensdff.shared.sim.scene import SceneError, SimWorld, build_world

log = logging.getLogger(__name__)


def free_fall_s(distance_m: float, gravity_m_s2: float) -> float:
    return math.sqrt(2.0 * distance_m / gravity_m_s2)


def buckets(held_s: float, protocol: TrialProtocol) -> dict[str, bool]:
    """The paper's "held > t s" buckets; the last (the full hold) counts as held >= t."""
    return {
        f"{t:g}": held_s >= t if t >= protocol.hold_duration_s else held_s > t
        for t in protocol.buckets_s
    }


@dataclass(frozen=True)
class TrialWorld:
    """A scene built once in its own PyBullet client, ready for any number of trials."""

    world: SimWorld
    hand: PybulletHand
    state_id: int  # `saveState` of the world as built: no contacts, nothing moving

    @property
    def client_id(self) -> int:
        return self.world.client_id


def scene_key(scene: Scene) -> str:
    """A digest of everything in `scene` that the built world depends on."""
    digest = hashlib.sha1(repr((scene.scene_id, float(scene.table_height_m))).encode())
    for item in scene.objects:
        digest.update(
            repr((item.name, item.category, item.seed, item.mass_kg, item.friction)).encode()
        )
        digest.update(np.ascontiguousarray(item.T_world_object, dtype=np.float64).tobytes())
    return digest.hexdigest()


class WorldCache:
    """Built trial worlds of one process, least recently used first out.

    Each world lives in its own headless client (DIRECT), so a cached scene never sees the
    bodies of another. `close` disconnects them all. `visual=False` builds the objects
    without render meshes: worlds for trials only (the same dynamics, a quicker build);
    `render-grasp` keeps them.
    """

    def __init__(
        self, max_worlds: int, library: ObjectLibrary | None = None, *, visual: bool = True
    ) -> None:
        if max_worlds < 1:
            raise ValueError(f"max_worlds must be at least 1, got {max_worlds}")
        self.max_worlds = max_worlds
        self.library = library
        self.visual = visual
        self._worlds: OrderedDict[str, TrialWorld] = OrderedDict()

    def __len__(self) -> int:
        return len(self._worlds)

    def get(self, scene: Scene) -> TrialWorld:
        """The built world of `scene` (built now if it is not cached)."""
        key = scene_key(scene)
        cached = self._worlds.get(key)
        if cached is not None:
            self._worlds.move_to_end(key)
            return cached
        while len(self._worlds) >= self.max_worlds:
            _, evicted = self._worlds.popitem(last=False)
            pybullet.disconnect(physicsClientId=evicted.client_id)
        client_id = pybullet.connect(pybullet.DIRECT)
        if client_id < 0:
            raise RuntimeError("PyBullet could not start a DIRECT client")
        try:
            world = build_world(scene, client_id, library=self.library, visual=self.visual)
            hand = load_hand(client_id, fixed_base=True)
            state_id = pybullet.saveState(physicsClientId=client_id)
        except BaseException:
            pybullet.disconnect(physicsClientId=client_id)
            raise
        built = TrialWorld(world=world, hand=hand, state_id=state_id)
        self._worlds[key] = built
        log.debug("built trial world for %s in client %d", scene.scene_id, client_id)
        return built

    def close(self) -> None:
        while self._worlds:
            _, world = self._worlds.popitem()
            pybullet.disconnect(physicsClientId=world.client_id)


def _contact_links(hand: PybulletHand, body_id: int) -> set[int]:
    contacts = pybullet.getContactPoints(
        bodyA=hand.body_id, bodyB=body_id, physicsClientId=hand.client_id
    )
    return {contact[3] for contact in contacts}


def _penetration_m(hand: PybulletHand, body_ids: list[int]) -> float:
    """The deepest overlap (m, >= 0) of the hand with any of `body_ids`."""
    deepest = 0.0
    for body_id in body_ids:
        closest = pybullet.getClosestPoints(
            hand.body_id, body_id, distance=0.0, physicsClientId=hand.client_id
        )
        for point in closest:
            deepest = max(deepest, -float(point[8]))
    return deepest


def _object_origin_world(loaded: LoadedObject) -> np.ndarray:
    """(3,) the object frame's origin in world; `object_pose` without the 4x4 algebra."""
    position, orientation = pybullet.getBasePositionAndOrientation(
        loaded.body_id, physicsClientId=loaded.client_id
    )
    # object origin = inertial position - R_world_inertial @ (inertial offset in inertial)
    offset = -loaded.T_object_inertial[:3, :3].T @ loaded.T_object_inertial[:3, 3]
    origin, _ = pybullet.multiplyTransforms(
        position, orientation, offset.tolist(), [0.0, 0.0, 0.0, 1.0]
    )
    return np.asarray(origin)


def _take_away(
    world: SimWorld, supports: list[int], hand: PybulletHand, protocol: TrialProtocol
) -> None:
    """Move every support far below the table, apart from each other (`away_*`)."""
    for rank, body_id in enumerate(supports):
        away_z = world.table_top_z_m - protocol.away_depth_m
        pybullet.resetBasePositionAndOrientation(
            body_id,
            [protocol.away_spacing_m * (rank + 1), 0.0, away_z],
            [0.0, 0.0, 0.0, 1.0],
            physicsClientId=hand.client_id,
        )
        pybullet.resetBaseVelocity(body_id, [0, 0, 0], [0, 0, 0], physicsClientId=hand.client_id)


def place_hand(built: TrialWorld, grasp: Grasp, protocol: TrialProtocol) -> None:
    """Restore `built` to its state as built, set the protocol's physics (gravity off) and
    put the hand at the grasp: palm at `T_world_palm`, fingers at `joints_pre_rad`."""
    client_id = built.client_id
    pybullet.restoreState(stateId=built.state_id, physicsClientId=client_id)
    pybullet.setTimeStep(protocol.time_step_s, physicsClientId=client_id)
    pybullet.setPhysicsEngineParameter(
        numSolverIterations=protocol.solver_iterations,
        solverResidualThreshold=protocol.solver_residual_threshold_m_s,
        deterministicOverlappingPairs=1,
        physicsClientId=client_id,
    )
    pybullet.setGravity(0.0, 0.0, 0.0, physicsClientId=client_id)
    set_palm_pose(built.hand, grasp.T_world_palm)
    reset_joints(built.hand, grasp.joints_pre_rad)
    drive_joints(built.hand, grasp.joints_pre_rad, protocol.joint_force_scale)


def close_fingers(
    world: SimWorld, hand: PybulletHand, target: str, grasp: Grasp, protocol: TrialProtocol
) -> int:
    """The closing phase, gravity off: pin the target where it rests, ramp the joint targets
    from the pre-shape to `joints_target_rad` over the first 80 % of `close_duration_s`,
    stop once the ramp is done and `contact_threshold` hand links touch the target; unpin.
    Returns the number of hand links touching the target at the end."""
    client_id = world.client_id
    target_body = world.objects[target].body_id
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
        check_deadline("while the fingers closed")
        alpha = min(1.0, (step + 1) / (protocol.close_ramp_fraction * close_steps))
        drive_joints(hand, pre + alpha * (goal - pre), protocol.joint_force_scale)
        pybullet.stepSimulation(physicsClientId=client_id)
        contacts = len(_contact_links(hand, target_body))
        if contacts >= protocol.contact_threshold and alpha >= 1.0:
            break
    pybullet.removeConstraint(pin, physicsClientId=client_id)
    return contacts


def run_trial(
    scene: Scene,
    target: str,
    grasp: Grasp,
    protocol: TrialProtocol,
    worlds: WorldCache,
) -> GraspResult:
    """Simulate one grasp in the world `worlds` holds for `scene` (built if not cached)."""
    if target not in {item.name for item in scene.objects}:
        raise SceneError(
            f"target {target!r} is not in scene {scene.scene_id!r}; "
            f"it has {', '.join(item.name for item in scene.objects) or 'no objects'}"
        )
    built = worlds.get(scene)
    world, hand, client_id = built.world, built.hand, built.client_id
    place_hand(built, grasp, protocol)

    target_object = world.objects[target]
    supports = [world.table_body_id] + [
        loaded.body_id for name, loaded in world.objects.items() if name != target
    ]
    pybullet.performCollisionDetection(physicsClientId=client_id)
    penetration = _penetration_m(hand, supports) > protocol.penetration_tolerance_m
    target_depth_m = _penetration_m(hand, [target_object.body_id])

    contacts = close_fingers(world, hand, target, grasp, protocol)
    # Clipped: the solver may leave a joint a hair past its limit.
    joints_at_contact = np.clip(read_joints(hand), JOINT_LOWER_RAD, JOINT_UPPER_RAD)

    # Gravity onset: only the hand can hold the object now.
    _take_away(world, supports, hand, protocol)
    pybullet.setGravity(0.0, 0.0, -protocol.gravity_m_s2, physicsClientId=client_id)
    # The hand's base is fixed, so the object's offset in the hand frame has the length of
    # its offset in world: the drop test needs no hand pose per step.
    start_world = _object_origin_world(target_object)
    hold_steps = round(protocol.hold_duration_s / protocol.time_step_s)
    dropped_after_s = protocol.hold_duration_s
    # Motor targets persist from step to step: set them once.
    drive_joints(hand, np.asarray(grasp.joints_target_rad), protocol.joint_force_scale)
    for step in range(hold_steps):
        check_deadline("during the hold")
        pybullet.stepSimulation(physicsClientId=client_id)
        moved = _object_origin_world(target_object) - start_world
        if float(moved @ moved) > protocol.drop_distance_m**2:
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
        target_penetration=target_depth_m > protocol.target_penetration_tolerance_m,
        joints_at_contact_rad=joints_at_contact,
    )
