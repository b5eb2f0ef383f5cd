"""The keystep benchmark runs both releases on one env and reports what the README table shows."""

import pytest

pytest.importorskip("sapien")

from benchmarks.env_throughput import measure, measure_observation  # noqa: E402

pytestmark = pytest.mark.sim


def test_both_releases_run_the_same_expert_episodes_and_observe_the_same_clouds():
    rows = measure("SugarPushButton-v0", "lowpoly", episodes=2)
    assert [row["release"] for row in rows] == ["current", "previous"]
    current, previous = rows
    assert current["success"] == previous["success"] == 2 and current["keysteps"] == previous["keysteps"] > 0
    for row in rows:
        assert row["keystep_s"] == pytest.approx(row["plan_s"] + row["execute_s"] + row["observe_s"])
        assert all(row[f"{part}_s"] > 0 for part in ("plan", "execute", "observe"))
    observation = measure_observation("SugarPushButton-v0", repeats=2)
    assert observation["same_clouds"] is True
    assert observation["speed_up"] == pytest.approx(observation["previous_s"] / observation["current_s"])
