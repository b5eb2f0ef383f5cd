import numpy as np
import pytest
from transforms3d.quaternions import quat2mat

from sugar_envs.approach import wrap_quarter_turn
from sugar_envs.base_task import DOWN_QUAT, keystep, sample_separated, top_down_quat


def test_top_down_quaternion_points_the_tool_down_and_turns_its_fingers_by_yaw():
    for yaw in (0.0, 0.3, -1.2):
        rotation = quat2mat(top_down_quat(yaw))
        assert np.allclose(rotation[:, 2], [0, 0, -1])  # tool z axis = approach direction
        assert np.allclose(rotation[:, 1], [np.sin(yaw), -np.cos(yaw), 0], atol=1e-9)
    assert np.allclose(top_down_quat(0.0), DOWN_QUAT)


def test_quarter_turn_wrap_is_equivalent_modulo_quarter_turns_and_near_zero():
    for yaw in np.linspace(-np.pi, np.pi, 37):
        g = wrap_quarter_turn(yaw)
        assert -np.pi / 4 <= g < np.pi / 4
        turns = (yaw - g) / (np.pi / 2)
        assert abs(turns - round(turns)) < 1e-9


def test_separated_samples_respect_distance_and_bounds():
    rng = np.random.RandomState(0)
    points = sample_separated(rng, 3, (-0.2, -0.2), (0.2, 0.2), 0.1)
    assert points.shape == (3, 2) and np.all(np.abs(points) <= 0.2)
    distances = [np.linalg.norm(points[i] - points[j]) for i in range(3) for j in range(i)]
    assert min(distances) >= 0.1
    with pytest.raises(RuntimeError, match="could not place"):
        sample_separated(rng, 5, (0, 0), (0.1, 0.1), 0.5)


def test_keystep_layout():
    k = keystep([1, 2, 3], [0, 1, 0, 0], gripper_open=False)
    assert k.dtype == np.float32 and k.tolist() == [1, 2, 3, 0, 1, 0, 0, 0]
