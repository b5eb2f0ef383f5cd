"""The grasp-width benchmark's table: bins, counts, rates and intervals against hand-computed values."""

import pytest

from benchmarks.grasp_widths import GraspWidthConfig, format_table, width_table
from sugar_policy.bc.evaluate import wilson_interval


def test_width_table_bins_trials_by_width():
    trials = [{"width": w, "lifted": lifted, "category": c} for w, lifted, c in
              [(0.004, False, "blob"), (0.012, False, "blob"), (0.012, True, "bowl"), (0.02, True, "blob"),
               (0.05, True, "cube"), (0.05, True, "cube")]]
    rows = width_table(trials, (0.01, 0.02))
    assert [(r["width_min_m"], r["width_max_m"]) for r in rows] == [(0.0, 0.01), (0.01, 0.02), (0.02, None)]
    assert [(r["trials"], r["lifts"]) for r in rows] == [(1, 0), (2, 1), (3, 3)]  # 0.02 falls in [0.02, inf)
    assert rows[1]["rate"] == 0.5 and rows[1]["interval"] == list(wilson_interval(1, 2))
    assert rows[2]["categories"] == {"cube": 2, "blob": 1}
    empty = width_table(trials, (0.001, 0.002))[1]
    assert empty["trials"] == 0 and empty["rate"] is None
    table = format_table(rows)
    assert "| 1.0 - 2.0 | 2 | 0.50 [" in table and "| >= 2.0 | 3 | 1.00 [" in table


@pytest.mark.parametrize("bad", [dict(split="val"), dict(objects=0), dict(edges=(0.02, 0.01)), dict(edges=()),
                                 dict(out="table.md")])
def test_bad_options_are_refused(bad):
    with pytest.raises(ValueError):
        GraspWidthConfig(**bad)
