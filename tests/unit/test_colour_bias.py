"""The colour-bias benchmark: painting only the scored objects, the table's counts by hand, bad options refused."""

import numpy as np
import pytest

from benchmarks.colour_bias import ColourBiasConfig, format_table, painted_corpus, score


class Arrays:
    """The two arrays of CorpusArrays that painting reads."""

    def __init__(self):
        self.points = np.zeros((3, 4, 6), np.float16)
        self.points[:, :, 3:] = 0.5
        self.instance_id = np.array([[1, 1, 0, 0], [1, 1, 1, 1], [1, 0, 0, 0]])


def test_painting_changes_only_the_object_points_of_the_rows():
    arrays = Arrays()
    painted = painted_corpus(arrays, [0, 1], np.array([0.2, 0.4, 0.6]))
    assert (arrays.points[:, :, 3:] == np.float16(0.5)).all()  # the original is untouched
    np.testing.assert_allclose(painted.points[0, :2, 3:], [[0.2, 0.4, 0.6]] * 2, atol=1e-3)
    np.testing.assert_array_equal(painted.points[0, 2:], arrays.points[0, 2:])  # the table's points
    np.testing.assert_allclose(painted.points[1, :, 3:], [[0.2, 0.4, 0.6]] * 4, atol=1e-3)
    np.testing.assert_array_equal(painted.points[2], arrays.points[2])  # a row not asked for
    assert painted.instance_id is arrays.instance_id


def test_a_row_counts_hits_per_category_and_the_wrong_names():
    row = score("red", ["cup", "cup", "cup", "blob"], ["mug", "cup", "mug", "cone"])
    assert row["top1"] == 0.25
    assert row["per_category"] == {"blob": {"hits": 0, "samples": 1}, "cup": {"hits": 1, "samples": 3}}
    assert row["named"] == {"mug": 2, "cone": 1}
    table = format_table([row]).splitlines()
    assert table[0] == "| colour | top-1 | blob | cup | most often named instead |"
    assert table[2] == "| red | 0.250 | 0/1 | 1/3 | mug 2, cone 1 |"


@pytest.mark.parametrize("bad", [dict(colours=("reddish",)), dict(samples=0), dict(batch_size=True),
                                 dict(out="bias.md")])
def test_bad_options_are_refused(bad):
    with pytest.raises(ValueError):
        ColourBiasConfig(checkpoint="sugar-cpu", data="corpus", **bad)
