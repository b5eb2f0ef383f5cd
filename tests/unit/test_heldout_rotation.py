"""The split of the held-out orientation error into the approach axis's tilt and the turn about it."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sugar_policy.bc.heldout import rotation_parts_deg


def wxyz(rotation: Rotation) -> np.ndarray:
    return rotation.as_quat()[:, [3, 0, 1, 2]]


@pytest.fixture
def expert() -> Rotation:
    return Rotation.random(64, random_state=0)


def test_a_turn_about_the_approach_axis_is_all_turn(expert):
    angle = np.linspace(0, 179, 64)
    predicted = expert * Rotation.from_euler("z", angle[:, None], degrees=True)  # about the tool's own z (its approach)
    total, tilt, turn = rotation_parts_deg(wxyz(predicted), wxyz(expert))
    np.testing.assert_allclose(turn, angle, atol=1e-4)
    np.testing.assert_allclose(total, angle, atol=1e-4)
    np.testing.assert_allclose(tilt, 0, atol=1e-4)


def test_a_tilt_about_the_closing_axis_is_all_tilt(expert):
    angle = np.linspace(0, 80, 64)
    predicted = expert * Rotation.from_euler("y", angle[:, None], degrees=True)  # the closing axis stays where it was
    total, tilt, turn = rotation_parts_deg(wxyz(predicted), wxyz(expert))
    np.testing.assert_allclose(tilt, angle, atol=1e-4)
    np.testing.assert_allclose(total, angle, atol=1e-4)
    np.testing.assert_allclose(turn, 0, atol=1e-4)


def test_the_total_is_the_sign_invariant_angle_and_the_parts_bound_it(expert):
    predicted = wxyz(Rotation.random(64, random_state=1))
    predicted[::2] *= -1  # the same rotations
    predicted[1::4] *= 3.0  # not unit: the total normalises only the expert's, the policy's are unit already
    unit = predicted / np.linalg.norm(predicted, axis=1, keepdims=True)
    total, tilt, turn = rotation_parts_deg(unit, 2.0 * wxyz(expert))
    reference = np.degrees((expert.inv() * Rotation.from_quat(unit[:, [1, 2, 3, 0]])).magnitude())
    np.testing.assert_allclose(total, reference, atol=1e-4)
    assert np.all(tilt <= total + 1e-4) and np.all((turn >= 0) & (turn <= 180))


def test_a_closing_axis_along_the_expert_approach_counts_as_a_quarter_turn():
    expert = Rotation.identity(1)
    predicted = Rotation.from_euler("x", [[90]], degrees=True)  # its closing axis y now lies along z
    _, tilt, turn = rotation_parts_deg(wxyz(predicted), wxyz(expert))
    np.testing.assert_allclose(tilt, 90, atol=1e-6)
    np.testing.assert_allclose(turn, 90, atol=1e-6)
