"""benchmarks/few_shot_bc.py on a tiny budget: a row per demo draw, the summary JSON, finished draws skipped."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim
ROOT = Path(__file__).resolve().parents[2]


def run_benchmark(out: Path, *seeds: str, steps: int = 2, check: bool = True) -> subprocess.CompletedProcess:
    command = [sys.executable, str(ROOT / "benchmarks" / "few_shot_bc.py"), "--demos", "2", "--steps", str(steps),
               "--episodes", "2", "--out", str(out), "--demo-seeds", *seeds]
    return subprocess.run(command, check=check, capture_output=True, text=True, cwd=ROOT)


def test_draws_are_trained_evaluated_and_summarised(tmp_path):
    table = run_benchmark(tmp_path, "0", "50").stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [d["demo_seed"] for d in summary["draws"]] == [0, 50] and summary["episodes"] == 2
    assert all(d["train_steps"] == 2 for d in summary["draws"])
    rates = [d["success_rate"] for d in summary["draws"]]
    assert summary["mean_success"] == pytest.approx(sum(rates) / 2)
    assert "mean" in table.splitlines()[-2]
    with_seeds = json.loads((tmp_path / "seed_50" / "eval" / "SugarReachTarget-v0.json").read_text())["seeds"]
    assert with_seeds == [200, 201]
    first_report = (tmp_path / "seed_0" / "train_report.json").read_text()
    run_benchmark(tmp_path, "0")  # finished: nothing retrained
    assert (tmp_path / "seed_0" / "train_report.json").read_text() == first_report
    assert json.loads((tmp_path / "summary.json").read_text())["draws"][0]["demo_seed"] == 0
    other_recipe = run_benchmark(tmp_path, "0", steps=3, check=False)
    assert other_recipe.returncode != 0 and "another recipe" in other_recipe.stderr
