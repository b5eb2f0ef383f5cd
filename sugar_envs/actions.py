"""The keystep action (pure numpy): tool position (3, world frame, m), quaternion w x y z (4), openness (1).

``keystep`` builds one (the scripted experts); ``parse_action`` validates one (the env's ``step``).

One rule for actions outside the action space: a wrong shape, NaN/inf or a zero quaternion is an error; any
other action is brought into the space (the quaternion normalised, the position clipped to the workspace box, the
openness clipped to [0, 1]) and the env reports in ``info["action_clipped"]`` whether the position or openness had
to be clipped. A target inside the box that the arm cannot reach is not an error either: ``info["planner_status"]``
says why the arm stayed.
"""

from __future__ import annotations

import numpy as np

QUAT_NORM_EPS = 1e-6
"""Quaternions shorter than this cannot be normalised into an orientation."""
OPEN_THRESHOLD = 0.5
"""Openness at or above which the gripper is commanded open."""


def keystep(position, quaternion, gripper_open: bool) -> np.ndarray:
    """One keystep action, (8,) float32."""
    return np.concatenate([np.asarray(position, float), np.asarray(quaternion, float),
                           [1.0 if gripper_open else 0.0]]).astype(np.float32)


def parse_action(action, low=None, high=None) -> tuple[np.ndarray, np.ndarray, bool, bool]:
    """Validate a keystep action; returns (position clipped to [low, high] if given, unit quaternion w x y z, open,
    whether the position or openness was clipped)."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape != (8,):
        raise ValueError(f"action must have shape (8,) = position (3), quaternion (4), openness (1); "
                         f"got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action contains NaN or inf: {array.tolist()}")
    quat = array[3:7]
    norm = np.linalg.norm(quat)
    if norm < QUAT_NORM_EPS:
        raise ValueError(f"action quaternion {quat.tolist()} has (near) zero norm")
    position = array[:3] if low is None else np.clip(array[:3], low, high)
    clipped = bool(np.any(position != array[:3]) or not 0.0 <= array[7] <= 1.0)
    return position, quat / norm, bool(array[7] >= OPEN_THRESHOLD), clipped
