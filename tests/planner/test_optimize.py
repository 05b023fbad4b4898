"""Primitive-based grasp optimisation: energy, limits, recovery of a known grasp, errors,
and (slow) optimised grasps holding a simulated can in PyBullet."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh
from lensdff.evaluator.config import TrialProtocol
from lensdff.evaluator.trials import WorldCache, run_trial
from lensdff.planner.config import PlannerConfig
from lensdff.planner.energy import DenseNeighbours, dense_energy
from lensdff.planner.grasp import plan_grasps, sample_only
from lensdff.planner.hand_points import (
    HandPoints,
    closing_direction,
    opened_preshape,
    pushed_target,
)
from lensdff.planner.optimize import (
    DemoGrasp,
    PlannedGrasp,
    energy_terms,
    optimize,
    prepare,
)
from lensdff.planner.ranking import (
    approach_ranked,
    approach_rise,
    clearance_ranked,
    preshape_depth_below,
)
from lensdff.planner.sampler import SampledGrasps, sample_grasps
from lensdff.shared.errors import BadRequestError
from lensdff.shared.grasping.features import FeatureConfig, FeatureField
from lensdff.shared.hand import primitive_mapping
from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_UPPER_RAD
from lensdff.shared.hand.primitives import command_from_joints_np, joints_from_command_np
from lensdff.shared.sim.objects import default_library
from lensdff.shared.sim.scene import make_scene
from test_sampler import can_cloud

D = 32
FAST = PlannerConfig(iterations=60, n_init=4)


def height_field(points: np.ndarray, normals: np.ndarray, seed: int = 0) -> FeatureField:
    """A rank-one field whose scalar grows with height (synthetic, no perception model)."""
    direction = np.random.default_rng(seed).normal(size=D).astype(np.float32)
    direction /= np.linalg.norm(direction)
    scalars = (0.2 + 8.0 * (points[:, 2] - points[:, 2].min())).astype(np.float32)
    return FeatureField(points, normals, scalars=scalars, direction=direction)


def wrap_demo(centre: np.ndarray) -> DemoGrasp:
    """The known-good can wrap of tests/grasps.py around a can axis through `centre`."""
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
    z = np.cross(x, y)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = centre - 0.036 * x - 0.055 * z
    joints = np.zeros(15)
    joints[0:3] = 0.25, 1.4, 1.1
    for finger in range(1, 5):
        joints[3 * finger + 1 : 3 * finger + 3] = 1.3, 1.0
    return DemoGrasp(T, joints, "cylindrical", demo_id="can-wrap")


def perturbed(demo: DemoGrasp, count: int, seed: int) -> SampledGrasps:
    """`count` copies of the demo grasp moved by 2 cm and turned by 8 deg, commands 0.2
    (of the demo's primitive)."""
    rng = np.random.default_rng(seed)
    T = np.tile(demo.T_world_palm, (count, 1, 1))
    shift = rng.normal(size=(count, 3))
    T[:, :3, 3] += 0.02 * shift / np.linalg.norm(shift, axis=1, keepdims=True)
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=(count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    T[:, :3, :3] = Rotation.from_rotvec(np.deg2rad(8.0) * axis).as_matrix() @ T[:, :3, :3]
    command = np.full((count, primitive_mapping(demo.primitive).mapping.shape[1]), 0.2)
    return SampledGrasps(
        primitive=demo.primitive,
        T_world_palm=T,
        joints=joints_from_command_np(demo.primitive, command),
        command=command,
        surface_point=T[:, :3, 3],
        approach_world=T[:, :3, 0],
        back_side=np.zeros(count, dtype=bool),
    )


@pytest.fixture(scope="module")
def can() -> tuple[FeatureField, DemoGrasp]:
    points, normals = can_cloud(3000)
    return height_field(points, normals), wrap_demo(np.array([0.0, 0.0, 0.05]))


def test_fk_table_matches_the_forward_kinematics() -> None:
    for primitive in ("cylindrical", "pinch"):
        table = HandPoints(PlannerConfig(), primitive)
        exact = HandPoints(PlannerConfig(fk_table_steps=None), primitive)
        k = primitive_mapping(primitive).command_dim
        command = torch.rand(6, k, generator=torch.Generator().manual_seed(0))
        joints = torch.as_tensor(joints_from_command_np(primitive, command.numpy()))
        joints = joints.float()
        T = torch.eye(4).expand(6, 4, 4)
        difference = table.world(command, joints, T) - exact.world(command, joints, T)
        assert difference.abs().max() < 1e-4  # 0.1 mm
        assert table.num_points == 275


@pytest.mark.parametrize("primitive", ["tripod", "hook"])
def test_preshape_table_matches_the_forward_kinematics_of_the_opened_joints(primitive) -> None:
    whole = dataclasses.replace(PlannerConfig(), inner_side_only=False)
    open_rad = PlannerConfig().preshape_open_rad_of(primitive)
    table = HandPoints(whole, primitive)
    table.set_preshape(open_rad)
    k = primitive_mapping(primitive).command_dim
    command = torch.rand(6, k, generator=torch.Generator().manual_seed(1))
    joints = torch.as_tensor(joints_from_command_np(primitive, command.numpy()))
    pre = opened_preshape(primitive, joints.numpy(), open_rad)  # (6, 15), as planned grasps
    exact = table.base_planes_of_fingers(table._fingers_fk(torch.as_tensor(pre).float()))
    tabulated = table.preshape_base_planes(command, None)
    assert tabulated.shape == (6, 3, 512)
    assert (tabulated - exact).abs().max() < 1e-4  # 0.1 mm
    # Without a table the same pre-shape comes from the FK at every call.
    fk = HandPoints(dataclasses.replace(whole, fk_table_steps=None), primitive)
    fk.set_preshape(open_rad)
    by_fk = fk.preshape_base_planes(command, joints.float())
    assert (by_fk - exact).abs().max() < 1e-5


def test_energy_decreases_and_joints_stay_within_limits(can) -> None:
    field, demo = can
    config = dataclasses.replace(FAST, iterations=0)
    initial = perturbed(demo, 4, seed=1)
    before = optimize(field, demo, field, "cylindrical", config, initial=initial)
    after = optimize(field, demo, field, "cylindrical", FAST, initial=initial)
    assert np.median([g.energy for g in after]) < 0.5 * np.median([g.energy for g in before])
    mapping = primitive_mapping("cylindrical")
    for grasp in after:
        assert np.all(grasp.joints >= mapping.lower - 1e-6)
        assert np.all(grasp.joints <= mapping.upper + 1e-6)
        assert np.all(grasp.joints_target >= JOINT_LOWER_RAD - 1e-9)
        assert np.all(grasp.joints_target <= JOINT_UPPER_RAD + 1e-9)
        assert np.all((grasp.command >= 0.0) & (grasp.command <= 1.0))
        # A cylindrical grasp starts from the primitive's open shape (docs/method.md).
        np.testing.assert_allclose(grasp.joints_pre, mapping.open_joints)
        R = grasp.T_world_palm[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert grasp.energy == pytest.approx(grasp.e_feat + FAST.lambda_norm * grasp.e_norm)
        assert grasp.demo_id == "can-wrap"
    energies = [grasp.energy for grasp in after]
    assert energies == sorted(energies)


def test_preshape_opens_from_the_optimised_joints_but_not_past_the_open_shape() -> None:
    mapping = primitive_mapping("pinch")
    closing = closing_direction("pinch")
    moved = closing != 0
    joints = mapping.open_joints + 0.6 * (mapping.closed_joints - mapping.open_joints)
    pre = opened_preshape("pinch", joints, 0.1)
    # Joints the primitive moves start 0.1 rad short of the optimised ones, or at the open
    # shape when that is closer; the ones it holds stay at the open shape.
    expected = np.where(
        closing > 0,
        np.maximum(joints - 0.1, mapping.open_joints),
        np.minimum(joints + 0.1, mapping.open_joints),
    )
    np.testing.assert_allclose(pre[moved], expected[moved])
    np.testing.assert_allclose(pre[~moved], mapping.open_joints[~moved])
    assert np.any(pre[moved] != mapping.open_joints[moved])
    np.testing.assert_allclose(opened_preshape("pinch", joints, np.inf), mapping.open_joints)
    np.testing.assert_allclose(opened_preshape("pinch", joints, 0.0)[moved], joints[moved])


def test_a_negative_preshape_opening_or_an_unknown_primitive_is_refused() -> None:
    with pytest.raises(BadRequestError, match="preshape_open_rad"):
        PlannerConfig(preshape_open_rad=-0.1)
    with pytest.raises(BadRequestError, match="'grip'"):
        PlannerConfig(preshape_open_primitives=("tripod", "grip"))


def test_tripod_grasps_start_from_their_optimised_joints_opened(can) -> None:
    field, demo = can
    tripod = DemoGrasp(
        T_world_palm=demo.T_world_palm,
        joints=primitive_mapping("tripod").closed_joints,
        primitive="tripod",
    )
    config = dataclasses.replace(FAST, iterations=20)
    assert "tripod" in config.preshape_open_primitives
    for grasp in optimize(field, tripod, field, "tripod", config, initial=perturbed(tripod, 2, 3)):
        np.testing.assert_allclose(
            grasp.joints_pre, opened_preshape("tripod", grasp.joints, config.preshape_open_rad)
        )
    assert config.preshape_open_rad_of("cylindrical") == np.inf


def _radius_height(T_world_palm: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 2): the palm origin's distance from the can axis, its height.
    The can and its height field are symmetric about the axis, so these are what the
    features can pin down."""
    position = T_world_palm[..., :3, 3]
    return np.stack([np.hypot(position[..., 0], position[..., 1]), position[..., 2]], -1)


def test_optimiser_moves_a_perturbed_grasp_back_toward_the_demo(can) -> None:
    """Demo field = test field = one can; start 2 cm and 8 deg off the demo, nearly open."""
    field, demo = can
    initial = perturbed(demo, 4, seed=2)
    result = optimize(
        field,
        demo,
        field,
        "cylindrical",
        dataclasses.replace(FAST, iterations=300),
        initial=initial,
    )
    target = _radius_height(demo.T_world_palm)
    start = np.linalg.norm(_radius_height(initial.T_world_palm) - target, axis=-1)
    end = [np.linalg.norm(_radius_height(g.T_world_palm) - target) for g in result]
    assert end[0] < 0.3 * np.median(start)
    assert np.median(end) < 0.5 * np.median(start)
    demo_command = command_from_joints_np("cylindrical", demo.joints)[0]
    assert abs(result[0].command[0] - demo_command) < 0.1  # the fingers close as in the demo
    assert abs(0.2 - demo_command) > 0.5


def test_gradients_reach_every_reduced_grasp_parameter(can) -> None:
    field, demo = can
    objective, state = prepare(
        field, demo, field, "cylindrical", perturbed(demo, 3, 3), FAST, 0.0, can_cloud(200)[0]
    )
    energy_terms(objective, state, refresh=True)["energy"].sum().backward()
    for parameter in state.parameters():
        assert parameter.grad is not None and torch.all(torch.isfinite(parameter.grad))
        assert parameter.grad.abs().sum() > 0


def test_dense_features_path_agrees_with_the_rank_one_path(can) -> None:
    field, demo = can
    dense = FeatureField(field.points, field.normals, features=field.dense_features())
    initial = perturbed(demo, 3, seed=4)
    config = dataclasses.replace(FAST, iterations=20)
    rank_one = optimize(field, demo, field, "cylindrical", config, initial=initial)
    full = optimize(dense, demo, dense, "cylindrical", config, initial=initial)
    np.testing.assert_allclose(
        [g.e_feat for g in rank_one], [g.e_feat for g in full], rtol=1e-3, atol=1e-6
    )


def test_the_gram_form_of_the_dense_energy_equals_the_direct_one_with_its_gradient() -> None:
    generator = torch.Generator().manual_seed(0)
    B, M, k, dim = 3, 7, 5, 48  # grasps, hand points, neighbours, feature dimension
    neighbours = torch.randn(B, M, k, dim, generator=generator)  # full rank, not rank-one
    demo = torch.randn(M, dim, generator=generator)
    raw = torch.rand(B, M, k, generator=generator)
    weights = (0.8 * raw / raw.sum(-1, keepdim=True)).requires_grad_(True)  # background 0.2
    direct = dense_energy(demo, (weights[..., None] * neighbours).sum(-2))
    (direct_grad,) = torch.autograd.grad(direct.sum(), weights)
    gram = DenseNeighbours.of(neighbours, demo).energy(weights)
    (gram_grad,) = torch.autograd.grad(gram.sum(), weights)
    assert gram.shape == (B,) and gram.dtype == weights.dtype
    torch.testing.assert_close(gram, direct, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gram_grad, direct_grad, rtol=1e-4, atol=1e-5)


def with_and_without_collision(can, initial: SampledGrasps, **kwargs):
    """The can's field optimised from `initial` with a strong collision penalty and with
    none: (on, off), each a list of planned grasps."""
    field, demo = can
    config = dataclasses.replace(FAST, iterations=100)
    on = optimize(
        field,
        demo,
        field,
        "cylindrical",
        dataclasses.replace(config, use_collision=True, collision_weight=10.0),
        initial=initial,
        **kwargs,
    )
    off = optimize(
        field,
        demo,
        field,
        "cylindrical",
        dataclasses.replace(config, use_collision=False),
        initial=initial,
        **kwargs,
    )
    return on, off


def sunk_wraps(demo: DemoGrasp) -> SampledGrasps:
    """Perturbed copies of the can wrap pushed 4 cm down: fingers into a table at z = 0."""
    initial = perturbed(demo, 4, seed=5)
    initial.T_world_palm[:, 2, 3] -= 0.04
    return initial


def test_collision_penalty_lifts_hand_points_out_of_the_table(can) -> None:
    on, off = with_and_without_collision(can, sunk_wraps(can[1]), table_z=0.0)
    hand = HandPoints(FAST, "cylindrical")

    def lowest(grasps) -> float:
        joints = torch.as_tensor(np.stack([g.joints for g in grasps]), dtype=torch.float32)
        T = torch.as_tensor(np.stack([g.T_world_palm for g in grasps]), dtype=torch.float32)
        return float(hand.world_fk(joints, T)[..., 2].min(dim=1).values.mean())

    assert lowest(on) > lowest(off)
    assert all(g.e_collision >= 0.0 for g in on)


def test_collision_penalty_lifts_the_pre_shape_out_of_the_table(can) -> None:
    # The penalty reads the whole hand in the pre-shape the grasp starts from (here the
    # cylindrical open shape, thumb extended), not only the optimised hand.
    on, off = with_and_without_collision(can, sunk_wraps(can[1]), table_z=0.0)
    assert preshape_depth_below(on, 0.0).mean() < preshape_depth_below(off, 0.0).mean()


def test_collision_penalty_keeps_the_hand_off_other_scene_points(can) -> None:
    # A neighbour where the thumb side of the initial wraps is: with the penalty the
    # optimised hands keep farther from its points.
    field, demo = can
    initial = perturbed(demo, 4, seed=5)
    whole = HandPoints(dataclasses.replace(FAST, inner_side_only=False), "cylindrical")
    start = whole.world_fk(
        torch.as_tensor(initial.joints[:1], dtype=torch.float32),
        torch.as_tensor(initial.T_world_palm[:1], dtype=torch.float32),
    )[0].numpy()
    centre = field.points.mean(axis=0)
    neighbour = start[np.linalg.norm(start - centre, axis=1) > 0.06]  # away from the can

    def closest(grasps) -> float:
        joints = torch.as_tensor(np.stack([g.joints for g in grasps]), dtype=torch.float32)
        T = torch.as_tensor(np.stack([g.T_world_palm for g in grasps]), dtype=torch.float32)
        points = whole.world_fk(joints, T).reshape(-1, 3).numpy()
        d = np.linalg.norm(points[:, None, :] - neighbour[None, :, :], axis=-1)
        return float((d < 0.01).mean())

    on, off = with_and_without_collision(can, initial, table_z=None, scene_points=neighbour)
    assert closest(on) < closest(off)


def test_clearance_ranking_puts_grasps_reaching_into_the_table_last() -> None:
    def grasp(height_m: float, energy: float) -> PlannedGrasp:
        T = np.eye(4)
        T[:3, :3] = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]  # palm x down
        T[2, 3] = height_m
        joints = primitive_mapping("pinch").open_joints
        return PlannedGrasp(
            "pinch", T, joints.copy(), joints.copy(), joints.copy(), np.zeros(1), energy=energy
        )

    low, high = grasp(0.0, 1.0), grasp(0.5, 2.0)  # the palm on the table, and 50 cm above
    depth = preshape_depth_below([low, high], 0.0)
    assert depth[0] > 0.05 and depth[1] == 0.0
    assert [g.energy for g in clearance_ranked([low, high], 0.0, 0.005)] == [2.0, 1.0]
    # Both clear of a table 1 m lower: the energy order stays.
    assert [g.energy for g in clearance_ranked([low, high], -1.0, 0.005)] == [1.0, 2.0]


def test_target_joints_are_pushed_past_contact() -> None:
    joints = joints_from_command_np("pinch", np.array([0.5]))
    target = pushed_target("pinch", joints, 0.2)
    moved = primitive_mapping("pinch").active
    np.testing.assert_allclose(target[~moved], joints[~moved])
    assert np.all(target[moved] >= joints[moved])
    assert np.all(target <= JOINT_UPPER_RAD)


def test_the_service_returns_the_lowest_energy_grasps_of_more_initial_ones(can) -> None:
    field, demo = can
    # Every initial grasp optimised to the end (successive halving: test_halving.py).
    config = dataclasses.replace(
        FAST, initial_per_grasp=3, max_approach_rise=np.inf, halving_rungs=()
    )
    every = optimize(field, demo, field, "cylindrical", dataclasses.replace(config, n_init=9))
    best = plan_grasps(field, demo, field, "cylindrical", 3, config)
    assert len(every) == 9 and len(best) == 3
    assert [g.energy for g in best] == [g.energy for g in every[:3]]
    assert best[-1].energy <= min(g.energy for g in every[3:])
    with pytest.raises(BadRequestError, match="num_grasps"):
        plan_grasps(field, demo, field, "cylindrical", 0, config)
    with pytest.raises(BadRequestError, match="initial_per_grasp"):
        PlannerConfig(initial_per_grasp=0)


def planned_with_approach(x_world: np.ndarray, energy: float) -> PlannedGrasp:
    """A planned grasp whose palm x axis (approach) is `x_world`; nothing else matters."""
    x = x_world / np.linalg.norm(x_world)
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, np.cross(x, y)], axis=1)
    zero = np.zeros(15)
    return PlannedGrasp("pinch", T, zero, zero, zero, np.zeros(1), energy=energy)


def test_grasps_reaching_up_from_below_are_ranked_after_the_others() -> None:
    down, level, up = np.array([0.2, 0, -1.0]), np.array([1.0, 0, 0]), np.array([1.0, 0, 1.0])
    grasps = [
        planned_with_approach(up, 0.1),
        planned_with_approach(level, 0.2),
        planned_with_approach(up, 0.3),
        planned_with_approach(down, 0.4),
    ]
    assert approach_rise(grasps[0]) == pytest.approx(np.sqrt(0.5))
    assert approach_rise(grasps[3]) < 0 and approach_rise(grasps[1]) == pytest.approx(0.0)
    ranked = approach_ranked(grasps, 0.15)
    assert [g.energy for g in ranked] == [0.2, 0.4, 0.1, 0.3]  # level ones first, each by energy
    assert approach_ranked(grasps, np.inf) == grasps  # inf: energy order alone
    with pytest.raises(BadRequestError, match="max_approach_rise"):
        PlannerConfig(max_approach_rise=-2.0)
    with pytest.raises(BadRequestError, match="max_approach_rise"):
        PlannerConfig(max_approach_rise=float("nan"))


def test_the_service_returns_rising_grasps_only_when_too_few_others_remain(can) -> None:
    field, demo = can
    config = dataclasses.replace(FAST, initial_per_grasp=3, max_approach_rise=0.0)
    every = optimize(field, demo, field, "cylindrical", dataclasses.replace(config, n_init=9))
    best = plan_grasps(field, demo, field, "cylindrical", 3, config)
    level = [g.energy for g in every if approach_rise(g) <= 0.0]
    rising = [g.energy for g in every if approach_rise(g) > 0.0]
    assert [g.energy for g in best] == (level + rising)[:3]
    assert [g.energy for g in best] != [g.energy for g in every[:3]]  # the rule took effect


def test_sampler_baseline_returns_unoptimised_grasps(can) -> None:
    field, _ = can
    grasps = sample_only(field, "cylindrical", FAST, table_z=0.0)
    assert len(grasps) == FAST.n_init and all(g.energy is None for g in grasps)
    expected = sample_grasps(
        field.points, field.normals, "cylindrical", FAST.n_init, FAST.seed, table_z=0.0
    )
    np.testing.assert_allclose(grasps[0].T_world_palm, expected.T_world_palm[0])
    assert grasps[0].to_message().primitive == "cylindrical"


def test_bad_input_is_a_bad_request(can) -> None:
    field, demo = can
    other = FeatureField(field.points, scalars=field.scalars, direction=np.ones(D + 1))
    with pytest.raises(BadRequestError, match="D=32"):
        optimize(field, demo, other, "cylindrical", FAST)
    with pytest.raises(BadRequestError, match="unknown grasp primitive"):
        optimize(field, demo, field, "power", FAST)
    with pytest.raises(BadRequestError, match="pinch"):
        optimize(field, demo, field, "pinch", FAST)
    with pytest.raises(BadRequestError, match="empty"):
        optimize(
            field, demo, FeatureField(np.zeros((0, 3)), features=np.zeros((0, D))), "cylindrical"
        )
    with pytest.raises(BadRequestError, match="joints"):
        DemoGrasp(np.eye(4), np.zeros(14), "cylindrical")
    with pytest.raises(BadRequestError):
        PlannerConfig(n_init=0)
    with pytest.raises(BadRequestError):
        FeatureConfig(k=0)


# ---- slow: optimised grasps in PyBullet ---------------------------------------------------
def _mesh_cloud(scene, count: int) -> tuple[np.ndarray, np.ndarray]:
    item = scene.objects[0]
    mesh = default_library().build(item.category, item.seed).mesh().copy()
    mesh.apply_transform(item.T_world_object)
    points, faces = trimesh.sample.sample_surface_even(mesh, count, seed=0)
    return points.astype(np.float32), mesh.face_normals[faces].astype(np.float32)


@pytest.mark.slow
def test_optimised_grasps_hold_a_simulated_can() -> None:
    """Demo: the known-good wrap on one can; test: a can of another size, other place."""
    demo_scene = make_scene(3, ["soup can"], n_objects=1)
    test_scene = make_scene(11, ["soup can"], n_objects=1)
    demo_points, demo_normals = _mesh_cloud(demo_scene, 3000)
    test_points, test_normals = _mesh_cloud(test_scene, 3000)
    demo_centre = demo_scene.objects[0].T_world_object[:3, 3] + np.array([0.0, 0.0, 0.06])
    demo = wrap_demo(demo_centre)
    grasps = optimize(
        height_field(demo_points, demo_normals),
        demo,
        height_field(test_points, test_normals),
        "cylindrical",
        PlannerConfig(),
        table_z=0.0,
    )
    worlds = WorldCache(max_worlds=1)
    try:
        target = test_scene.objects[0].name
        held = [
            run_trial(test_scene, target, grasp.to_message(), TrialProtocol(), worlds)
            for grasp in grasps
        ]
    finally:
        worlds.close()
    held_s = [result.held_s for result in held]
    print("held_s by rank:", [round(value, 2) for value in held_s])
    assert max(held_s) >= TrialProtocol().hold_duration_s
