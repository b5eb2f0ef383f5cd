"""What the behaviour-cloning benchmarks share: demos collected once per draw, a training run that is skipped when
finished, resumed when unfinished and refused when made with another recipe, and an evaluation that is reused
while its episodes are the ones asked for."""

from __future__ import annotations

import json
import multiprocessing
import time
from dataclasses import replace
from fractions import Fraction
from pathlib import Path

from sugar_envs.files import write_json_atomic
from sugar_envs.options import EnvOptions
from sugar_policy.bc.collect import CollectConfig, collect, git_commit
from sugar_policy.bc.demo_format import DemoFile, demo_path
from sugar_policy.bc.evaluate import evaluate_tasks
from sugar_policy.bc.train import TrainConfig, load_run_config, train, with_init_lr
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.model.pretrained import RunLayout, resolve_policy_dir

TRAIN_REPORT = "train_report.json"


def is_trained(root: Path) -> bool:
    """Whether the run folder ``root`` (the parent of the run directory) holds a finished training."""
    return (root / TRAIN_REPORT).exists()


def ensure_demos(tasks: tuple[str, ...], demos: int, directory: Path, seed: int, workers: int = 1,
                 env: EnvOptions | None = None) -> None:
    """``demos`` demos of every task in ``directory`` (collected from ``seed`` on where missing), recorded with the
    env options ``env`` (default: the defaults; a file recorded with others is an error)."""
    env = EnvOptions() if env is None else env
    missing = []
    for task in tasks:
        if demo_path(directory, task).exists():
            with DemoFile(demo_path(directory, task), task_id=task, env_options=env) as demo:
                if len(demo.seeds) >= demos:
                    continue  # no collection, so runs of one draw in parallel processes do not contend for its lock
        missing.append(task)
    if missing:
        collect(CollectConfig(tasks=tuple(missing), demos=demos, out=str(directory), seed=seed, workers=workers,
                              env=env))


def refuse_other_recipe(config: TrainConfig) -> None:
    """SystemExit when ``config.out`` holds a run made with another recipe."""
    run_dir = Path(config.out)
    saved = load_run_config(run_dir)[0] if RunLayout(run_dir).config.exists() else None
    effective = with_init_lr(config) if config.init is not None else config
    if saved is not None and replace(saved, out=effective.out, data=effective.data) != effective:
        raise SystemExit(f"{run_dir} was trained with another recipe; choose another --out")


def train_run(config: TrainConfig) -> dict:
    """Train ``config`` once: a finished run is reused, an unfinished one resumed, one made with another recipe
    refused. Returns ``train_report.json`` of the run's folder: minutes and steps of the last (or only) training
    call, the step it resumed from (None: trained from the start in one call), and ``run_train_minutes``, the
    run's own training time over all its segments (``RunLayout.training_seconds``, whoever trained them)."""
    refuse_other_recipe(config)
    run_dir = Path(config.out)
    report_file = run_dir.parent / TRAIN_REPORT
    layout = RunLayout(run_dir)
    if not report_file.exists():
        start = time.perf_counter()
        latest = layout.latest() if layout.config.exists() else None
        resumed_from = None if latest is None else SugarPolicy.from_pretrained(latest).step
        step = SugarPolicy.from_pretrained(train(config, resume=latest is not None)).step
        seconds = layout.training_seconds()
        write_json_atomic(report_file, {"train_minutes": (time.perf_counter() - start) / 60, "train_steps": step,
                                        "resumed_from_step": resumed_from,
                                        "run_train_minutes": None if seconds is None else seconds / 60})
    return json.loads(report_file.read_text())


def _train_with_threads(config: TrainConfig, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    return train_run(config)


def train_runs(configs: list[TrainConfig], threads: int | None = None) -> list[dict]:
    """``train_run`` of every config; the unfinished ones all at once in spawned processes of ``threads`` torch
    threads each (in this process with torch's default threads when ``threads`` is None). Returns the reports in
    order. Recipes are checked here first: a refusal in a pool worker would hang the pool."""
    for config in configs:
        refuse_other_recipe(config)
    pending = [c for c in configs if not is_trained(Path(c.out).parent)]
    if threads is None:
        for config in pending:
            train_run(config)
    elif pending:
        with multiprocessing.get_context("spawn").Pool(len(pending)) as pool:
            pool.starmap(_train_with_threads, [(config, threads) for config in pending])
    return [json.loads((Path(c.out).parent / TRAIN_REPORT).read_text()) for c in configs]


def evaluate_run(run_dir: Path, tasks: list[str], episodes: int, seed: int, workers: int = 1,
                 checkpoint: Path | None = None, out: Path | None = None) -> dict[str, dict]:
    """Per-task evaluation reports of a run's ``checkpoint`` (default: its latest) in ``out`` (default
    ``<run>/../eval/<task>.json``), computed where missing or made on other episodes or another checkpoint."""
    out = run_dir.parent / "eval" if out is None else out
    directory = resolve_policy_dir(checkpoint or run_dir)  # what a report names, without loading the weights
    wanted = list(range(seed, seed + episodes))
    reports, missing = {}, []
    for task in tasks:
        path = out / f"{task}.json"
        report = json.loads(path.read_text()) if path.exists() else None
        if report is not None and report["seeds"] == wanted and report["checkpoint"] == str(directory):
            reports[task] = report
        else:
            missing.append(task)
    if missing:
        policy = SugarPolicy.from_pretrained(directory, "cpu")
        for report in evaluate_tasks(policy, missing, episodes, seed, {task: [0] for task in missing}, out=out,
                                     commit=git_commit(), workers=workers):
            reports[report["task"]] = report
    return {task: reports[task] for task in tasks}


SELECTION_FILE = "selection.json"


def select_checkpoint(run_dir: Path, tasks: list[str], candidates: int, episodes: int, seed: int,
                      workers: int = 1) -> Path:
    """The best of a run's last ``candidates`` checkpoints by mean success over ``tasks`` on validation episodes
    (``episodes`` per task from ``seed``; the later checkpoint wins a tie), as the evaluation protocol selects
    one. Each candidate's reports go to ``<run>/../selection/<checkpoint>/``, the scores to ``selection.json``."""
    checkpoints = RunLayout(run_dir).intact_checkpoints()[-candidates:]
    if not checkpoints:
        raise FileNotFoundError(f"{run_dir}: no checkpoint to select from")
    root = run_dir.parent / "selection"
    scores = {}
    for checkpoint in checkpoints:
        reports = evaluate_run(run_dir, tasks, episodes, seed, workers, checkpoint=checkpoint,
                               out=root / checkpoint.name)
        # exact, so that a tie is a tie: summed as floats, 0.76 can come out as 0.7599999999999999
        scores[checkpoint.name] = sum(Fraction(r["successes"], r["episodes"]) for r in reports.values()) / len(tasks)
    best = max(checkpoints, key=lambda c: (scores[c.name], c.name))
    write_json_atomic(root / SELECTION_FILE, {"seed": seed, "episodes": episodes, "selected": best.name,
                                              "mean_success": {name: float(v) for name, v in scores.items()}})
    return best


def heldout_run(run_dir: Path, tasks: list[str], data: Path, checkpoint: Path | None = None) -> dict[str, dict]:
    """Teacher-forced keystep errors (``sugar-bc heldout``) of a run's ``checkpoint`` (default: its latest) on the
    held-out demos in ``data``, per task (``<run>/../heldout/<task>.json``), computed where missing or made on
    another checkpoint or other demos."""
    from sugar_policy.bc.heldout import keystep_errors, write_report

    out = run_dir.parent / "heldout"
    directory = resolve_policy_dir(checkpoint or run_dir)
    policy = None
    reports = {}
    for task in tasks:
        path = out / f"{task}.json"
        report = json.loads(path.read_text()) if path.exists() else None
        if report is None or report["checkpoint"] != str(directory) or report["data"] != str(data):
            policy = policy or SugarPolicy.from_pretrained(directory, "cpu")
            report = keystep_errors(policy, data, task)
            write_report(report, out)
        reports[task] = report
    return reports
