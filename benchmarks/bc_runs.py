"""What the behaviour-cloning benchmarks share: demos collected once per draw, a training run that is skipped when
finished, resumed when unfinished and refused when made with another recipe, and an evaluation that is reused
while its episodes are the ones asked for."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

from sugar_envs.files import write_json_atomic
from sugar_policy.bc.collect import CollectConfig, collect, git_commit
from sugar_policy.bc.demo_format import DemoFile, demo_path
from sugar_policy.bc.evaluate import evaluate_tasks
from sugar_policy.bc.train import TrainConfig, load_run_config, train, with_init_lr
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.model.pretrained import RunLayout

TRAIN_REPORT = "train_report.json"


def ensure_demos(tasks: tuple[str, ...], demos: int, directory: Path, seed: int, workers: int = 1) -> None:
    """``demos`` demos of every task in ``directory`` (collected from ``seed`` on where missing)."""
    missing = []
    for task in tasks:
        if demo_path(directory, task).exists():
            with DemoFile(demo_path(directory, task), task_id=task) as demo:
                if len(demo.seeds) >= demos:
                    continue  # no collection, so runs of one draw in parallel processes do not contend for its lock
        missing.append(task)
    if missing:
        collect(CollectConfig(tasks=tuple(missing), demos=demos, out=str(directory), seed=seed, workers=workers))


def train_run(config: TrainConfig) -> dict:
    """Train ``config`` once: a finished run is reused, an unfinished one resumed, one made with another recipe
    refused. Returns ``train_report.json`` (minutes, steps) of the run's folder."""
    run_dir = Path(config.out)
    report_file = run_dir.parent / TRAIN_REPORT
    layout = RunLayout(run_dir)
    saved = load_run_config(run_dir)[0] if layout.config.exists() else None
    effective = with_init_lr(config) if config.init is not None else config
    if saved is not None and replace(saved, out=effective.out, data=effective.data) != effective:
        raise SystemExit(f"{run_dir} was trained with another recipe; choose another --out")
    if not report_file.exists():
        start = time.perf_counter()
        resume = saved is not None and layout.latest() is not None
        step = SugarPolicy.from_pretrained(train(config, resume=resume)).step
        write_json_atomic(report_file, {"train_minutes": (time.perf_counter() - start) / 60, "train_steps": step})
    return json.loads(report_file.read_text())


def evaluate_run(run_dir: Path, tasks: list[str], episodes: int, seed: int, workers: int = 1) -> dict[str, dict]:
    """Per-task evaluation reports of a run (``<run>/../eval/<task>.json``), computed where missing or made on other
    episodes."""
    out = run_dir.parent / "eval"
    wanted = list(range(seed, seed + episodes))
    reports, missing = {}, []
    for task in tasks:
        path = out / f"{task}.json"
        report = json.loads(path.read_text()) if path.exists() else None
        if report is not None and report["seeds"] == wanted:
            reports[task] = report
        else:
            missing.append(task)
    if missing:
        policy = SugarPolicy.from_pretrained(run_dir, "cpu")
        for report in evaluate_tasks(policy, missing, episodes, seed, {task: [0] for task in missing}, out=out,
                                     commit=git_commit(), workers=workers):
            reports[report["task"]] = report
    return {task: reports[task] for task in tasks}
