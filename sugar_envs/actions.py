"""The keystep action (pure numpy): tool position (3, world frame, m), quaternion w x y z (4), openness (1).

``keystep`` builds one (the scripted experts); ``parse_action`` validates one (the env's ``step``).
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


def parse_action(action) -> tuple[np.ndarray, np.ndarray, bool]:
    """Validate a keystep action and return (position, unit quaternion w x y z, open)."""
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
    return array[:3], quat / norm, bool(array[7] >= OPEN_THRESHOLD)
