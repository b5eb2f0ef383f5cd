"""Random placements and colour draws the tasks share (pure numpy; the generator is the episode's)."""

from __future__ import annotations

import numpy as np

from sugar_envs.colors import COLOURS


def sample_separated(rng: np.random.RandomState, count: int, low, high, min_distance: float,
                     max_tries: int = 1000) -> np.ndarray:
    """``count`` points uniform in the box [low, high], pairwise at least ``min_distance`` apart."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    points: list[np.ndarray] = []
    for _ in range(max_tries):
        candidate = rng.uniform(low, high)
        if all(np.linalg.norm(candidate - p) >= min_distance for p in points):
            points.append(candidate)
            if len(points) == count:
                return np.stack(points)
    raise RuntimeError(f"could not place {count} points {min_distance} m apart in {low}..{high}")


def other_colour_indices(rng: np.random.RandomState, exclude: int, count: int) -> list[int]:
    """``count`` distinct indices of ``COLOURS``, none equal to ``exclude``."""
    choices = [i for i in range(len(COLOURS)) if i != exclude]
    return [int(i) for i in rng.choice(choices, size=count, replace=False)]
