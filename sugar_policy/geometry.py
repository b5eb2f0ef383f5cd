"""Small rotation helpers shared by the policy side (numpy; no simulator)."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(quat) -> np.ndarray:
    """(4,) quaternion w x y z (any norm > 0) -> (3, 3) rotation matrix."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
