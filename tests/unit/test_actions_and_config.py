import numpy as np
import pytest

from sugar_envs.actions import keystep, parse_action
from sugar_envs.observation import ObservationConfig, observation_space


def test_action_quaternion_is_normalised():
    position, quat, open_, clipped = parse_action([0.1, 0.2, 0.3, 0, 2, 0, 0, 0.7])
    assert np.allclose(position, [0.1, 0.2, 0.3]) and np.allclose(quat, [0, 1, 0, 0]) and open_ is True
    assert parse_action([0, 0, 0, 1, 0, 0, 0, 0.49])[2] is False and clipped is False


def test_positions_and_openness_outside_the_space_are_clipped_and_flagged():
    low, high = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0])
    position, _, open_, clipped = parse_action([2.0, -0.5, -0.2, 1, 0, 0, 0, 0.2], low, high)
    assert position.tolist() == [1.0, -0.5, 0.0] and clipped is True and open_ is False
    _, _, open_, clipped = parse_action([0, 0, 0.5, 1, 0, 0, 0, 1.3], low, high)
    assert clipped is True and open_ is True
    position, _, _, clipped = parse_action([0.3, 0.2, 0.1, 1, 0, 0, 0, 1.0], low, high)
    assert position.tolist() == [0.3, 0.2, 0.1] and clipped is False


@pytest.mark.parametrize("bad, message", [
    ([np.nan, 0, 0, 1, 0, 0, 0, 1], "NaN or inf"),
    ([0, 0, 0, 1, 0, np.inf, 0, 1], "NaN or inf"),
    ([0, 0, 0, 0, 0, 0, 0, 1], "zero norm"),
    ([0, 0, 0, 1, 0, 0, 0], r"shape \(8,\)"),
    (np.zeros((2, 8)), r"shape \(8,\)"),
])
def test_bad_actions_raise_with_a_reason(bad, message):
    with pytest.raises(ValueError, match=message):
        parse_action(bad)


def test_keystep_layout_is_what_parse_action_reads():
    k = keystep([1, 2, 3], [0, 1, 0, 0], gripper_open=False)
    assert k.dtype == np.float32 and k.tolist() == [1, 2, 3, 0, 1, 0, 0, 0]
    position, quat, open_, _ = parse_action(keystep([0.1, 0.2, 0.3], [0, 0, 0, 3], gripper_open=True))
    assert np.allclose(position, [0.1, 0.2, 0.3]) and np.allclose(quat, [0, 0, 0, 1]) and open_ is True


def test_observation_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ValueError, match="unknown observation option"):
        ObservationConfig.from_dict({"num_point": 10})
    with pytest.raises(ValueError, match="num_points"):
        ObservationConfig(num_points=0)
    with pytest.raises(ValueError, match="image_size"):
        ObservationConfig(image_size=8)
    with pytest.raises(ValueError, match="workspace_low"):
        ObservationConfig(workspace_low=(0, 0, 1), workspace_high=(1, 1, 0.5))
    assert ObservationConfig.from_dict({"num_points": 1024}).num_points == 1024


def test_observation_space_matches_the_documented_contract():
    space = observation_space(ObservationConfig(num_points=512))
    assert space["pointcloud"].shape == (512, 6) and space["pointcloud"].dtype == np.float32
    assert space["instance_id"].shape == (512,) and space["instance_id"].dtype == np.int32
    assert space["gripper_pose"].shape == (7,)
    assert space["gripper_open"].shape == (1,)
    assert space["keystep"].shape == (1,) and space["keystep"].dtype == np.int32
    assert space["instruction"].contains("pick up the red block and lift it up to the target")
