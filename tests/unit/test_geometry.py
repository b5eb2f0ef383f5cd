import numpy as np
import pytest
from transforms3d.euler import euler2quat
from transforms3d.quaternions import quat2mat

from sugar_envs.geometry import (
    DOWN_QUAT,
    MIN_APPROACH_OFFSET,
    ROBOT_BASE_POSITION,
    approach_offset,
    camera_up_for,
    heading,
    horizontal_quat,
    reachable_approach,
    rotate_z,
    rotation_2d,
    rotation_z,
    tool_yaw,
    top_down_quat,
    wrap_half_turn,
    wrap_quarter_turn,
    yaw_quat,
)

ANGLES = np.linspace(-7, 7, 101)


def test_rotation_z_is_the_matrix_of_the_yaw_quaternion_and_of_rotate_z():
    for angle in ANGLES:
        rotation = rotation_z(angle)
        assert np.allclose(rotation[:2, :2], rotation_2d(angle)) and np.allclose(rotation[:, 2], [0, 0, 1])
        assert np.allclose(rotation @ rotation.T, np.eye(3)) and np.isclose(np.linalg.det(rotation), 1)
        assert np.allclose(quat2mat(yaw_quat(angle)), rotation)
        assert np.allclose(yaw_quat(angle), euler2quat(0, 0, angle))
        vector = np.array([0.3, -0.2, 0.7])
        assert np.allclose(rotate_z(vector, angle), rotation @ vector)
        assert np.allclose(rotate_z(vector[:2], angle), rotation_2d(angle) @ vector[:2])
    assert np.allclose(rotation_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0])  # counter-clockwise seen from above


def test_heading_is_the_unit_vector_at_an_angle_for_scalars_and_arrays():
    assert np.allclose(heading(np.pi / 2), [0, 1])
    vectors = heading(ANGLES)
    assert vectors.shape == (len(ANGLES), 2) and np.allclose(np.linalg.norm(vectors, axis=1), 1)
    assert np.allclose(np.arctan2(vectors[:, 1], vectors[:, 0]), np.angle(np.exp(1j * ANGLES)))


def test_top_down_quaternion_points_the_tool_down_and_turns_its_fingers_by_yaw():
    for yaw in (0.0, 0.3, -1.2):
        rotation = quat2mat(top_down_quat(yaw))
        assert np.allclose(rotation[:, 2], [0, 0, -1])  # tool z axis = approach direction
        assert np.allclose(rotation[:, 1], [np.sin(yaw), -np.cos(yaw), 0], atol=1e-9)
    assert np.allclose(top_down_quat(0.0), DOWN_QUAT)


def test_tool_yaw_reads_back_a_top_down_yaw():
    for yaw in (-2.0, 0.0, 0.7, 3.0):
        # tool pointing down (a half turn about x), then turned by yaw about the world z axis
        top_down = np.array([0.0, np.cos(yaw / 2), np.sin(yaw / 2), 0.0])
        assert tool_yaw(top_down) == pytest.approx(yaw, abs=1e-9)
        assert tool_yaw(top_down_quat(yaw)) == pytest.approx(yaw, abs=1e-9)


def test_wraps_fold_into_their_ranges_modulo_their_turns():
    for angle in ANGLES:
        half, quarter = wrap_half_turn(angle), wrap_quarter_turn(angle)
        assert -np.pi / 2 <= half < np.pi / 2 and -np.pi / 4 <= quarter < np.pi / 4
        for wrapped, turn in ((half, np.pi), (quarter, np.pi / 2)):
            turns = (angle - wrapped) / turn
            assert abs(turns - round(turns)) < 1e-9


def test_approach_offset_is_the_signed_angle_from_the_base_to_target_line():
    target = np.array([0.0, 0.0, 0.1])  # straight ahead of the base, along +x
    assert ROBOT_BASE_POSITION[0] < 0 and ROBOT_BASE_POSITION[1] == 0
    assert approach_offset([1.0, 0.0, 0.0], target) == pytest.approx(0)
    assert approach_offset([0.0, 1.0, 0.0], target) == pytest.approx(np.pi / 2)
    assert approach_offset([0.0, -1.0, 0.0], target) == pytest.approx(-np.pi / 2)
    assert camera_up_for([0.0, 1.0, 0.0], target) and not camera_up_for([0.0, -1.0, 0.0], target)


def test_reachable_approach_turns_only_approaches_too_close_to_the_line():
    target = np.array([0.1, 0.05, 0.2])
    for angle in np.linspace(-np.pi, np.pi, 73):
        approach = np.array([*heading(angle), 0.0])
        turned = reachable_approach(approach, target)
        assert np.isclose(np.linalg.norm(turned), 1) and turned[2] == 0
        assert abs(approach_offset(turned, target)) >= MIN_APPROACH_OFFSET - 1e-9
        if abs(approach_offset(approach, target)) >= MIN_APPROACH_OFFSET:
            assert np.array_equal(turned, approach)


def test_horizontal_quaternion_points_along_the_approach_with_the_camera_by_the_rule():
    target = np.array([0.1, 0.0, 0.2])
    for approach in ([0.5, 0.8, 0.0], [0.5, -0.8, 0.0], [-1.0, 0.2, 0.0]):
        rotation = quat2mat(horizontal_quat(approach, target))
        assert np.allclose(rotation[:, 2], np.array(approach) / np.linalg.norm(approach))
        assert np.isclose(rotation[2, 1], 0)  # fingers close horizontally
        assert np.allclose(rotation[:, 0], [0, 0, 1 if camera_up_for(approach, target) else -1])
        assert np.isclose(np.linalg.det(rotation), 1)
