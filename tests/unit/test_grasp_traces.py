"""benchmarks/grasp_traces.py on hand-made eval and held-out reports."""

import json

import numpy as np
import pytest
from transforms3d.quaternions import qmult

from benchmarks.grasp_traces import main, parse_run, trace_summary

TASK = "SugarPickLift-v0"
DOWN = [0.0, 1.0, 0.0, 0.0]  # w x y z: half a turn about x, the tool pointing down


def turned(quaternion, degrees):
    """``quaternion`` turned about its own z by ``degrees`` (w x y z)."""
    half = np.radians(degrees) / 2
    return qmult(quaternion, [np.cos(half), 0.0, 0.0, np.sin(half)]).tolist()


def episode(success, grasped, turn):
    state = {"success": success, "grasped": False}
    trace = [{"action": [0, 0, 0.1, *DOWN, 1.0], "task_state": state},
             {"action": [0, 0, 0.0, *turned(DOWN, turn), 0.0], "task_state": {**state, "grasped": grasped}}]
    return {"seed": 0, "success": success, "trace": trace}


def write_run(root, name, episodes, position, rotation):
    (root / name / "eval").mkdir(parents=True)
    (root / name / "eval" / f"{TASK}.json").write_text(json.dumps({"results": episodes}))
    (root / name / "heldout").mkdir()
    rows = [{"keystep": 0, "position_median_cm": 9.0, "rotation_median_deg": 90.0},
            {"keystep": 1, "position_median_cm": position, "rotation_median_deg": rotation}]
    (root / name / "heldout" / f"{TASK}.json").write_text(json.dumps({"keysteps": rows}))
    return f"{name}={root / name / 'eval'}:{root / name / 'heldout'}"


def test_the_summary_counts_grasps_and_measures_the_turn():
    summary = trace_summary({"results": [episode(True, True, 10.0), episode(False, False, 30.0),
                                         episode(False, True, 20.0)]})
    assert summary["episodes"] == 3 and summary["successes"] == 1 and summary["ever_grasped"] == 2
    assert summary["turn_first_two_keysteps_deg"] == pytest.approx(20.0, abs=1e-6)
    no_grasp_state = {"results": [{"success": True, "trace": [{"action": [0] * 3 + DOWN + [1], "task_state": {}}]}]}
    assert trace_summary(no_grasp_state)["ever_grasped"] is None
    assert trace_summary(no_grasp_state)["turn_first_two_keysteps_deg"] is None


def test_successes_are_ranked_against_the_heldout_errors(tmp_path, capsys):
    runs = [write_run(tmp_path, f"r{i}", [episode(j < 4 - i, True, 5.0) for j in range(4)], position=1.0 + i,
                      rotation=[5.0, 30.0, 10.0, 20.0][i]) for i in range(4)]
    result = main(["--task", TASK, "--keystep", "1", "--out", str(tmp_path / "out.json"),
                   *[arg for run in runs for arg in ("--run", run)]])
    assert [row["successes"] for row in result["runs"]] == [4, 3, 2, 1]
    assert [row["heldout"]["position_median_cm"] for row in result["runs"]] == [1.0, 2.0, 3.0, 4.0]
    assert result["spearman"]["successes"]["position_median_cm"]["rho"] == pytest.approx(-1.0)
    assert abs(result["spearman"]["successes"]["rotation_median_deg"]["rho"]) < 1
    assert result["spearman"]["ever_grasped"]["position_median_cm"]["rho"] is None  # every run grasps 4 of 4
    assert json.loads((tmp_path / "out.json").read_text()) == result
    assert "Spearman" in capsys.readouterr().out


def test_bad_run_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="NAME=EVAL_DIR"):
        parse_run("no-equals-sign")
    name, evaluation, heldout = parse_run("a=x")
    assert (name, str(evaluation), heldout) == ("a", "x", None)
    run = write_run(tmp_path, "r", [episode(True, True, 0.0)], 1.0, 1.0)
    with pytest.raises(ValueError, match="no keystep 3"):
        main(["--task", TASK, "--keystep", "3", "--run", run, "--out", str(tmp_path / "o.json")])
