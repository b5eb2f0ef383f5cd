"""Geometry the scripted experts use to pick approach poses the planner's screw motion reaches without hitting
the task objects (the planner itself knows only the robot and the table).

mplib's screw planner follows a constant twist: for top-down tool poses that differ by a turn about the vertical,
the tool centre moves on a circular arc about a vertical axis while its height changes linearly.
"""

from __future__ import annotations

import numpy as np

from sugar_envs.geometry import heading, rotation_2d

OPEN_FINGER_REACH = 0.05
"""Half span (m) of the open Panda fingertips along the tool's y axis (8 cm opening plus the fingers)."""


def screw_path(start: np.ndarray, start_yaw: float, goal: np.ndarray, goal_yaw: float,
               fractions: np.ndarray) -> np.ndarray:
    """(F, 3) tool positions of the screw motion between two top-down poses at the given path fractions."""
    turn = goal_yaw - start_yaw
    heights = start[2] + fractions * (goal[2] - start[2])
    if abs(turn) < 1e-6:
        return np.column_stack([start[:2] + fractions[:, None] * (goal[:2] - start[:2]), heights])
    rotation = rotation_2d(turn)
    # the fixed point c of the planar motion: goal = c + R (start - c)
    centre = np.linalg.solve(np.eye(2) - rotation, goal[:2] - rotation @ start[:2])
    points = np.stack([centre + rotation_2d(turn * f) @ (start[:2] - centre) for f in fractions])
    return np.column_stack([points, heights])


def open_fingers_clear(start: np.ndarray, start_yaw: float, goal: np.ndarray, goal_yaw: float,
                       obstacle_xy: np.ndarray, obstacle_radius: float, obstacle_top: float,
                       clearance: float, samples: int = 50) -> bool:
    """Whether the open fingertips, on the screw path from ``start`` to ``goal``, stay ``clearance`` away from an
    upright obstacle (a vertical cylinder of ``obstacle_radius`` around ``obstacle_xy``, up to ``obstacle_top``):
    above it, or beside it. The fingertips span the tool's y axis, at the tool centre's height."""
    fractions = np.linspace(0.0, 1.0, samples)
    path = screw_path(start, start_yaw, goal, goal_yaw, fractions)
    finger_angle = start_yaw + fractions * (goal_yaw - start_yaw) + np.pi / 2
    finger_axis = heading(finger_angle)
    offset = np.asarray(obstacle_xy)[:2] - path[:, :2]
    along = np.clip(np.sum(offset * finger_axis, axis=1), -OPEN_FINGER_REACH, OPEN_FINGER_REACH)
    gap = np.linalg.norm(offset - along[:, None] * finger_axis, axis=1)
    low = path[:, 2] < obstacle_top + clearance
    near = gap < obstacle_radius + clearance
    return not np.any(low & near)
