"""benchmarks/few_shot_bc.py on a tiny budget: a row per (draw, training seed), the summary JSON, finished runs
skipped, another recipe refused."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mani_skill")
pytestmark = pytest.mark.sim
ROOT = Path(__file__).resolve().parents[2]


def run_benchmark(out: Path, seeds: list[str], train_seeds: list[str], steps: int = 2,
                  check: bool = True) -> subprocess.CompletedProcess:
    command = [sys.executable, str(ROOT / "benchmarks" / "few_shot_bc.py"), "--demos", "2", "--steps", str(steps),
               "--episodes", "2", "--out", str(out), "--demo-seeds", *seeds, "--train-seeds", *train_seeds]
    return subprocess.run(command, check=check, capture_output=True, text=True, cwd=ROOT)


def test_runs_are_trained_evaluated_and_summarised(tmp_path):
    table = run_benchmark(tmp_path, ["0", "50"], ["0", "1"]).stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [(r["demo_seed"], r["train_seed"]) for r in summary["runs"]] == [(0, 0), (0, 1), (50, 0), (50, 1)]
    assert all(r["train_steps"] == 2 for r in summary["runs"]) and summary["episodes"] == 2
    rates = [r["success_rate"] for r in summary["runs"]]
    assert summary["mean_success"] == pytest.approx(sum(rates) / 4)
    assert summary["mean_success_per_draw"]["50"] == pytest.approx((rates[2] + rates[3]) / 2)
    assert "mean per draw" in table
    assert json.loads((tmp_path / "draw_50" / "train_1" / "eval" / "SugarReachTarget-v0.json").read_text())[
        "seeds"] == [200, 201]
    configs = [json.loads((tmp_path / "draw_0" / f"train_{t}" / "run" / "config.json").read_text()) for t in (0, 1)]
    assert [c["train"]["trainer"]["seed"] for c in configs] == [0, 1]
    assert configs[0]["train"]["data"] == configs[1]["train"]["data"]  # one demo draw, two training seeds
    first_report = (tmp_path / "draw_0" / "train_0" / "train_report.json").read_text()
    run_benchmark(tmp_path, ["0"], ["0"])  # finished: nothing retrained
    assert (tmp_path / "draw_0" / "train_0" / "train_report.json").read_text() == first_report
    other_recipe = run_benchmark(tmp_path, ["0"], ["0"], steps=3, check=False)
    assert other_recipe.returncode != 0 and "another recipe" in other_recipe.stderr
