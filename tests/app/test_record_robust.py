"""The perturbations that rank held demo grasps by robustness (`record.perturbed`)."""

import numpy as np
import pytest
from lensdff.app.record import perturbed
from scipy.spatial.transform import Rotation


@pytest.mark.parametrize("seed", range(20))
def test_perturbed_stays_within_its_bounds_and_is_a_pose(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    moved = perturbed(T, 0.005, 0.05, rng)
    assert np.linalg.norm(moved[:3, 3] - T[:3, 3]) <= 0.005 + 1e-12
    turn = Rotation.from_matrix(moved[:3, :3] @ T[:3, :3].T).magnitude()
    assert turn <= 0.05 + 1e-9
    np.testing.assert_allclose(moved[:3, :3] @ moved[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(moved[3], [0, 0, 0, 1])


def test_perturbed_moves_and_leaves_the_input_alone() -> None:
    T = np.eye(4)
    moved = perturbed(T, 0.005, 0.05, np.random.default_rng(0))
    assert not np.allclose(moved, T)
    np.testing.assert_array_equal(T, np.eye(4))
