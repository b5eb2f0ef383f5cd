import numpy as np
import pytest

from sugar_envs.colors import COLOURS
from sugar_envs.sampling import other_colour_indices, sample_separated


def test_separated_samples_respect_distance_and_bounds():
    rng = np.random.RandomState(0)
    points = sample_separated(rng, 3, (-0.2, -0.2), (0.2, 0.2), 0.1)
    assert points.shape == (3, 2) and np.all(np.abs(points) <= 0.2)
    distances = [np.linalg.norm(points[i] - points[j]) for i in range(3) for j in range(i)]
    assert min(distances) >= 0.1
    with pytest.raises(RuntimeError, match="could not place"):
        sample_separated(rng, 5, (0, 0), (0.1, 0.1), 0.5)


def test_other_colours_are_distinct_and_never_the_excluded_one():
    rng = np.random.RandomState(1)
    for exclude in range(len(COLOURS)):
        drawn = other_colour_indices(rng, exclude, 3)
        assert len(set(drawn)) == 3 and exclude not in drawn
        assert all(isinstance(i, int) and 0 <= i < len(COLOURS) for i in drawn)
