"""Record scripted-expert demonstrations through the keystep env (``sugar-bc collect``).

Attempt i of a task uses seed ``seed + i`` and variation ``variations[i % len(variations)]``; a failed expert
episode is counted and skipped, and the demos kept are the first ``demos`` successful seeds in order, whatever
the number of workers, so a collection is reproducible and a re-run resumes where the last one stopped.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro
from tqdm import tqdm

from sugar_envs.options import EnvOptions
from sugar_policy.bc.demo_format import (
    DemoFile,
    Episode,
    WriterLock,
    consolidate,
    demo_path,
    file_metadata,
    pending_parts,
    write_part,
)


@dataclass(frozen=True)
class TaskReport:
    """What ``collect`` did for one task (a row of its table)."""

    task: str
    demos: int
    new_demos: int
    expert_failures: int
    seconds_per_demo: float
    file_bytes: int


@dataclass(frozen=True)
class CollectConfig:
    """``sugar-bc collect``: record scripted-expert demonstrations into one HDF5 file per task."""

    tasks: tuple[str, ...]
    """Registered task ids, or ``all``."""
    out: str
    """Directory of the ``<task_id>.h5`` files."""
    demos: int = 10
    """Successful demonstrations wanted per task."""
    variations: str = "0"
    """``0``, ``all`` or a comma-separated list of variation ids; attempt i uses the (i mod count)-th."""
    seed: int = 0
    """First episode seed; attempt i uses seed + i."""
    workers: int = 1
    """Processes running episodes in parallel (each holds its own env)."""
    max_failures: int | None = None
    """Expert failures tolerated per task before giving up (default max(10, demos))."""
    env: Annotated[EnvOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=EnvOptions)
    """Options of the keystep envs, recorded in each file (``--num-points``, ``--robot-mesh``, ...)."""

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        if self.demos < 1:
            raise ValueError(f"demos must be >= 1, got {self.demos}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.max_failures is not None and self.max_failures < 0:
            raise ValueError(f"max_failures must be >= 0 (or None for max(10, demos)), got {self.max_failures}")
        if self.env.variation != EnvOptions.variation:
            raise ValueError("collect sets each episode's variation from --variations; leave the env's "
                             f"default variation at {EnvOptions.variation}")


def parse_variations(text: str, num_variations: int) -> list[int]:
    """``0`` / ``all`` / ``1,4,7`` -> variation ids, each checked against the task's count."""
    if text == "all":
        return list(range(num_variations))
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--variations must be 'all' or comma-separated ints, got {text!r}") from None
    bad = [v for v in values if not 0 <= v < num_variations]
    if not values or bad:
        raise ValueError(f"variations {bad or text!r} out of range: this task has {num_variations}")
    return values


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


_ENVS: dict = {}


def _env(task_id: str, env_options: EnvOptions):
    key = (task_id, env_options)
    if key not in _ENVS:
        _ENVS[key] = env_options.make(task_id)
    return _ENVS[key]


def record_episode(task_id: str, seed: int, variation: int, env_options: EnvOptions) -> Episode | None:
    """Run the expert once; the recorded episode on success, None on failure."""
    from sugar_envs.rollout import run_expert

    rollout = run_expert(_env(task_id, env_options), seed, variation)
    if not rollout.success:
        return None
    info, observations, actions = rollout.info, rollout.observations, rollout.actions
    return Episode(
        seed=seed, variation=variation, instruction=info["instruction"], instruction_index=0,
        instructions=tuple(info["instructions"]),
        xyz=np.stack([o["pointcloud"][:, :3] for o in observations]),
        rgb=np.stack([np.round(o["pointcloud"][:, 3:] * 255) for o in observations]).astype(np.uint8),
        instance_id=np.stack([o["instance_id"] for o in observations]),
        gripper=np.stack([np.concatenate([o["gripper_pose"], o["gripper_open"]]) for o in observations]),
        actions=np.stack(actions),
    )


def _attempt(task_id: str, seed: int, variation: int, env_options: EnvOptions, out: str, metadata: dict):
    """Worker job: record one episode and write its part file; returns (seed, succeeded, seconds)."""
    _env(task_id, env_options).unwrapped.start_simulator()  # not part of the time per demo
    start = time.perf_counter()
    episode = record_episode(task_id, seed, variation, env_options)
    if episode is not None:
        write_part(out, task_id, metadata, episode)
    return seed, episode is not None, time.perf_counter() - start


class InterruptLatch:
    """Ctrl-C raises KeyboardInterrupt as usual and is also remembered: Python prints and drops an interrupt that
    lands in a callback (a weakref finaliser run inside a simulator step), so the collection loop re-raises a
    remembered one between episodes instead of running to the end."""

    def __enter__(self) -> InterruptLatch:
        self.hit = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.hit = True
        raise KeyboardInterrupt

    def check(self) -> None:
        if self.hit:
            raise KeyboardInterrupt

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _serial_attempts(jobs: list[tuple], latch: InterruptLatch):
    for job in jobs:
        latch.check()
        yield _attempt(*job)


def collect_task(config: CollectConfig, task_id: str, executor: ProcessPoolExecutor | None) -> TaskReport:
    from sugar_envs import __version__, get_task

    spec = get_task(task_id)
    variations = parse_variations(config.variations, spec.num_variations)
    env_options = config.env
    metadata = file_metadata(task_id, env_options, __version__, git_commit())
    max_failures = config.max_failures if config.max_failures is not None else max(10, config.demos)
    out = Path(config.out)
    with WriterLock(out, task_id), InterruptLatch() as latch:
        if pending_parts(out, task_id):  # an earlier run was killed: its finished episodes come first
            consolidate(out, task_id, metadata)
        existing: set[int] = set()
        if demo_path(out, task_id).exists():
            with DemoFile(demo_path(out, task_id), task_id=task_id, env_options=env_options) as demo:
                existing = set(demo.seeds)
        accepted, failures, seconds = set(), 0, []
        attempt = 0
        bar = tqdm(total=config.demos, initial=min(len(existing), config.demos), desc=task_id, unit="demo")
        try:
            while len(existing | accepted) < config.demos:
                need = config.demos - len(existing | accepted)
                batch = []
                while len(batch) < max(need, config.workers):
                    seed = config.seed + attempt
                    if seed not in existing:
                        batch.append((seed, variations[attempt % len(variations)]))
                    attempt += 1
                jobs = [(task_id, s, v, env_options, str(out), metadata) for s, v in batch]
                results = (executor.map(_attempt, *zip(*jobs, strict=True)) if executor is not None
                           else _serial_attempts(jobs, latch))
                for seed, succeeded, took in results:  # in seed order, as they finish (bar per episode)
                    if not succeeded:
                        failures += 1
                    elif len(existing | accepted) < config.demos:
                        accepted.add(seed)
                        seconds.append(took)
                        bar.update(1)
                latch.check()
                if failures > max_failures:
                    raise RuntimeError(f"{task_id}: the expert failed {failures} times (limit {max_failures}); "
                                       f"kept {len(existing | accepted)} of {config.demos} demos")
        finally:
            bar.close()
            # keep every finished episode the run was asked for, also after Ctrl-C or an error above
            # (the parts hold the accepted seeds and, after an interruption, any other finished ones)
            done = sorted(int(p.stem.split("_")[1]) for p in pending_parts(out, task_id))
            keep = existing | set(done[: max(0, config.demos - len(existing))])
            if pending_parts(out, task_id) or demo_path(out, task_id).exists():
                consolidate(out, task_id, metadata, keep_seeds=keep)
        path = demo_path(out, task_id)
        return TaskReport(task_id, len(existing | accepted), len(accepted), failures,
                          float(np.mean(seconds)) if seconds else 0.0, path.stat().st_size)


def _single_threaded_worker() -> None:
    # one core per worker: lavapipe and OpenMP otherwise each spread over every core and the workers thrash
    # (on 2 cores, 2 workers gave no speed-up over 1 without this)
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def collect(config: CollectConfig) -> list[TaskReport]:
    """Collect every task of ``config``; returns one report per task."""
    Path(config.out).mkdir(parents=True, exist_ok=True)
    executor = None
    if config.workers > 1:
        executor = ProcessPoolExecutor(max_workers=config.workers, mp_context=get_context("spawn"),
                                       initializer=_single_threaded_worker)
    try:
        return [collect_task(config, task_id, executor) for task_id in config.tasks]
    finally:
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)


def format_reports(reports: list[TaskReport]) -> str:
    lines = [f"{'task':<24} {'demos':>6} {'new':>5} {'expert fails':>12} {'s/demo':>7} {'MB':>7} {'kB/demo':>8}"]
    for r in reports:
        lines.append(f"{r.task:<24} {r.demos:>6} {r.new_demos:>5} {r.expert_failures:>12} "
                     f"{r.seconds_per_demo:>7.2f} {r.file_bytes / 1e6:>7.2f} {r.file_bytes / 1e3 / r.demos:>8.1f}")
    return "\n".join(lines)
