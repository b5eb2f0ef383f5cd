import numpy as np

from sugar_envs.approach import open_fingers_clear, screw_path


def _se2(x: float, y: float, yaw: float) -> np.ndarray:
    return np.array([[np.cos(yaw), -np.sin(yaw), x], [np.sin(yaw), np.cos(yaw), y], [0, 0, 1]])


def _matrix_power(transform: np.ndarray, fraction: float) -> np.ndarray:
    """T^fraction for a planar rigid motion, through its eigen-decomposition (independent of screw_path)."""
    values, vectors = np.linalg.eig(transform)
    return np.real(vectors @ np.diag(values**fraction) @ np.linalg.inv(vectors))


def test_screw_path_is_the_constant_twist_motion_between_the_poses():
    start, goal = np.array([0.1, -0.2, 0.3]), np.array([-0.15, 0.25, 0.05])
    start_yaw, goal_yaw = 0.4, 1.5
    fractions = np.linspace(0, 1, 7)
    path = screw_path(start, start_yaw, goal, goal_yaw, fractions)
    relative = _se2(*goal[:2], goal_yaw) @ np.linalg.inv(_se2(*start[:2], start_yaw))
    for fraction, point in zip(fractions, path, strict=True):
        expected = _matrix_power(relative, fraction) @ np.array([*start[:2], 1.0])
        assert np.allclose(point[:2], expected[:2], atol=1e-9)
    assert np.allclose(path[[0, -1]], [start, goal])
    assert np.allclose(path[:, 2], np.linspace(0.3, 0.05, 7))


def test_screw_path_without_turn_is_a_straight_line():
    path = screw_path(np.zeros(3), 0.3, np.array([1.0, 2.0, 3.0]), 0.3, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(path, [[0, 0, 0], [0.5, 1, 1.5], [1, 2, 3]])


def test_open_fingers_clear_sees_an_obstacle_below_the_path_and_beside_the_finger_span():
    post, radius, top = np.array([0.5, 0.0]), 0.02, 0.3
    start, low_goal, high_goal = np.array([0, 0, 0.2]), np.array([1.0, 0, 0.2]), np.array([1.0, 0, 0.6])
    # passing straight through the post, then above it
    assert not open_fingers_clear(start, 0.0, low_goal, 0.0, post, radius, top, clearance=0.01)
    assert open_fingers_clear(start + [0, 0, 0.4], 0.0, high_goal, 0.0, post, radius, top, clearance=0.01)
    # 6 cm to the side: the fingers (along the tool's y axis at yaw 0) reach 5 cm, plus the post and margin
    beside = np.array([0.5, 0.06])
    assert not open_fingers_clear(start, 0.0, low_goal, 0.0, beside, radius, top, clearance=0.01)
    # turned a quarter, the fingers span the path instead: the same post is missed
    assert open_fingers_clear(start, np.pi / 2, low_goal, np.pi / 2, beside, radius, top, clearance=0.01)
