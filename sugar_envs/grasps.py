"""Horizontal tool orientations (``top_down_quat`` in ``base_task`` covers the vertical ones).

Measured with the screw planner from the rest pose: a horizontal tool is reached when it points at least
``MIN_APPROACH_OFFSET`` to one side of the line from the robot's base to the target, with the wrist camera up
when it points to the left of that line and down when to the right; straight along the line, the screw motion
fails in every roll. ``camera_up_for`` encodes the rule and ``horizontal_quat`` applies it.
"""

from __future__ import annotations

import numpy as np
from transforms3d.quaternions import mat2quat

from sugar_envs.robot import BASE_POSE

MIN_APPROACH_OFFSET = np.deg2rad(20)
"""Smallest angle (rad) between a horizontal approach and the base-to-target line that the screw motion handles."""


def approach_offset(approach, target) -> float:
    """Signed angle (rad, counter-clockwise positive) from the base-to-``target`` line to ``approach``."""
    radial = np.asarray(target, float)[:2] - BASE_POSE.p[:2]
    return float(np.arctan2(np.cross(radial, approach[:2]), np.dot(radial, approach[:2])))


def reachable_approach(approach, target) -> np.ndarray:
    """``approach`` turned (about z) just enough to be ``MIN_APPROACH_OFFSET`` off the base-to-target line."""
    offset = approach_offset(approach, target)
    if abs(offset) >= MIN_APPROACH_OFFSET:
        return np.asarray(approach, float)
    turn = np.copysign(MIN_APPROACH_OFFSET, offset if offset != 0 else 1.0) - offset
    c, s = np.cos(turn), np.sin(turn)
    return np.array([c * approach[0] - s * approach[1], s * approach[0] + c * approach[1], 0.0])


def camera_up_for(approach, target) -> bool:
    """Whether the horizontal tool along ``approach`` at ``target`` is reached from rest with the camera up."""
    return approach_offset(approach, target) >= 0


def horizontal_quat(approach, target) -> np.ndarray:
    """Tool (w x y z) pointing along the horizontal ``approach`` at ``target``, fingers closing horizontally."""
    z_axis = np.array([approach[0], approach[1], 0.0], float)
    z_axis /= np.linalg.norm(z_axis)
    x_axis = np.array([0.0, 0.0, 1.0 if camera_up_for(approach, target) else -1.0])
    return mat2quat(np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1))
