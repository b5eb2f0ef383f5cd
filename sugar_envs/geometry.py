"""Rotations about the vertical and the tool orientations the scripted experts command (pure numpy).

Quaternions are w x y z. A top-down tool points along world -z; its yaw is the angle of its x axis (the wrist
camera's side) in the world xy plane, and its fingers close along its y axis.

Horizontal tool orientations follow a rule measured with the screw planner from the rest pose: a horizontal tool
is reached when it points at least ``MIN_APPROACH_OFFSET`` to one side of the line from the robot's base to the
target, with the wrist camera up when it points to the left of that line and down when to the right; straight
along the line, the screw motion fails in every roll. ``camera_up_for`` encodes the rule and ``horizontal_quat``
applies it.
"""

from __future__ import annotations

import numpy as np
from transforms3d.quaternions import mat2quat, qmult

ROBOT_BASE_POSITION = np.array([-0.615, 0.0, 0.0], np.float32)
"""Robot base on ManiSkill's table scene (world, m): behind the workspace, table top at z = 0. float32 as SAPIEN
stores poses, so the experts compute with exactly the simulated base (``robot.BASE_POSE`` is made from it)."""
DOWN_QUAT = np.array([0.0, 1.0, 0.0, 0.0])
"""Tool pointing straight down, fingers closing along world y (the rest pose is a quarter turn from it:
``top_down_quat(pi / 2)``)."""
MIN_APPROACH_OFFSET = np.deg2rad(20)
"""Smallest angle (rad) between a horizontal approach and the base-to-target line that the screw motion handles."""


def rotation_z(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about the z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_2d(angle: float) -> np.ndarray:
    """(2, 2) rotation by ``angle`` (rad) in the plane."""
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def rotate_z(vector, angle: float) -> np.ndarray:
    """``vector`` (x, y[, z]) rotated by ``angle`` (rad) about the z axis; z is kept."""
    vector = np.asarray(vector, float)
    c, s = np.cos(angle), np.sin(angle)
    out = vector.copy()
    out[0], out[1] = c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]
    return out


def heading(angle) -> np.ndarray:
    """Unit xy vector(s) at ``angle`` (rad, scalar or array) from the x axis: shape (..., 2)."""
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def yaw_quat(angle: float) -> np.ndarray:
    """(4,) quaternion w x y z of a turn by ``angle`` (rad) about the z axis."""
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def wrap_half_turn(angle: float) -> float:
    """Angle folded into [-pi/2, pi/2): a parallel gripper is the same after a half turn."""
    return (angle + np.pi / 2) % np.pi - np.pi / 2


def wrap_quarter_turn(angle: float) -> float:
    """Angle folded into [-pi/4, pi/4): for the closed fingers, whose outline is about square."""
    return (angle + np.pi / 4) % (np.pi / 2) - np.pi / 4


def top_down_quat(yaw: float) -> np.ndarray:
    """Tool pointing down, turned by ``yaw`` (rad) about the world z axis."""
    return qmult(yaw_quat(yaw), DOWN_QUAT)


def tool_yaw(quat) -> float:
    """Yaw (rad) of a top-down tool orientation: the angle of its x axis in the world xy plane."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


def approach_offset(approach, target) -> float:
    """Signed angle (rad, counter-clockwise positive) from the base-to-``target`` line to ``approach``."""
    radial = np.asarray(target, float)[:2] - ROBOT_BASE_POSITION[:2]
    return float(np.arctan2(np.cross(radial, approach[:2]), np.dot(radial, approach[:2])))


def reachable_approach(approach, target) -> np.ndarray:
    """Horizontal ``approach`` turned (about z) just enough to be ``MIN_APPROACH_OFFSET`` off the base-to-target
    line."""
    offset = approach_offset(approach, target)
    if abs(offset) >= MIN_APPROACH_OFFSET:
        return np.asarray(approach, float)
    turn = np.copysign(MIN_APPROACH_OFFSET, offset if offset != 0 else 1.0) - offset
    return rotate_z([approach[0], approach[1], 0.0], turn)


def camera_up_for(approach, target) -> bool:
    """Whether the horizontal tool along ``approach`` at ``target`` is reached from rest with the camera up."""
    return approach_offset(approach, target) >= 0


def horizontal_quat(approach, target) -> np.ndarray:
    """Tool pointing along the horizontal ``approach`` at ``target``, fingers closing horizontally."""
    z_axis = np.array([approach[0], approach[1], 0.0], float)
    z_axis /= np.linalg.norm(z_axis)
    x_axis = np.array([0.0, 0.0, 1.0 if camera_up_for(approach, target) else -1.0])
    return mat2quat(np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1))
