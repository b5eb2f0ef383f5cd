"""Closed-loop evaluation of a trained policy (``sugar-bc eval``), the protocol of ``docs/tasks.md``.

Episode i of a task uses seed ``seed + i`` (new scenes, not stored demos) and the task's keystep limit; the
env retries each keystep like SUGAR's evaluator. Writes ``<out>/<task_id>.json`` per task (success rate with a
95% Wilson interval, seeds, checkpoint, commit) and returns the rows of the printed table.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import threading
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sugar_envs.catalog import task_sources
from sugar_envs.collection import collection_deferred
from sugar_envs.files import write_json_atomic
from sugar_policy.model.policy import SugarPolicy


@dataclass(frozen=True)
class EvalConfig:
    """``sugar-bc eval``: closed-loop episodes of a trained policy on new scenes."""

    checkpoint: str
    """Run directory, checkpoint directory or saved policy."""
    tasks: tuple[str, ...] | None = None
    """Tasks to evaluate (or ``all``); default: the tasks the policy was trained on."""
    episodes: int = 25
    """Episodes per task."""
    seed: int = 200
    """Episode i uses seed + i (the protocol's test scenes start at 200)."""
    variations: str = "0"
    """``0``, ``all`` or a list like ``0,3,5``; episode i uses the (i mod count)-th."""
    record: int = 0
    """Write a picture strip of the camera views after each keystep of the first N episodes."""
    out: str | None = None
    """Directory of the per-task JSON (default: RUN/eval next to the checkpoint's run)."""
    device: str = "auto"
    """``auto`` (CUDA if available), ``cpu`` or ``cuda``."""
    workers: int = 1
    """Processes the episodes are spread over (results identical to 1, episode by episode: the policy runs on
    one thread in every process)."""

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.record < 0:
            raise ValueError(f"episodes must be >= 1 and record >= 0, got {self.episodes}, {self.record}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be an int >= 1, got {self.workers!r}")


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def run_episode(policy: SugarPolicy, env, task_id: str, episode_seed: int, variation: int, record: bool = False,
                out: Path | None = None) -> dict:
    """One closed-loop episode: its seed, variation, success, keysteps, final gripper pose, and per keystep what was
    asked and what came of it (``trace``: the action, the planner's status, how far the arm stayed from the asked
    position, and the task's own conditions after it), which says at which keystep a failed episode went wrong."""
    obs, info = env.reset(seed=episode_seed, options={"variation": variation})
    policy.reset(seed=episode_seed)
    frames = [env.render()] if record else []
    trace = []
    done = False
    while not done:
        action = policy.select_action(obs)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        trace.append({"action": [round(float(v), 5) for v in action], "planner_status": str(info["planner_status"]),
                      "position_error_m": round(float(info["position_error"]), 5), "attempts": int(info["attempts"]),
                      "action_clipped": bool(info["action_clipped"]), "task_state": info["task_state"]})
        if record:
            frames.append(env.render())
    if record and out is not None:
        _save_strip(frames, out / f"{task_id}_seed{episode_seed}.png",
                    f"{task_id} seed {episode_seed}: {info['instruction']} -> "
                    f"{'success' if info['success'] else 'failure'}")
    return {"seed": episode_seed, "variation": variation, "success": bool(info["success"]),
            "keysteps": int(obs["keystep"][0]), "final_gripper_pose": [float(v) for v in obs["gripper_pose"]],
            "trace": trace}


def task_report(policy: SugarPolicy, task_id: str, variations: list[int], results: list[dict], commit: str,
                out: Path | None) -> dict:
    episodes = len(results)
    successes = sum(r["success"] for r in results)
    low, high = wilson_interval(successes, episodes)
    report = {"task": task_id, "success_rate": successes / episodes, "ci95": [low, high], "successes": successes,
              "episodes": episodes, "seeds": [r["seed"] for r in results], "variations": variations,
              "results": results, "checkpoint": str(policy.source), "step": policy.step, "commit": commit}
    if out is not None:
        write_json_atomic(out / f"{task_id}.json", report)
    return report


def evaluate_task(policy: SugarPolicy, task_id: str, episodes: int, seed: int, variations: list[int],
                  record: int = 0, out: Path | None = None, commit: str = "unknown") -> dict:
    """Run ``episodes`` closed-loop episodes of ``task_id`` in the env options the policy was trained with."""
    if episodes < 1 or record < 0:
        raise ValueError(f"episodes must be >= 1 and record >= 0, got {episodes}, {record}")
    env = policy.env_options.make(task_id, render_mode="rgb_array" if record else None)
    results = [run_episode(policy, env, task_id, seed + i, variations[i % len(variations)], i < record, out)
               for i in range(episodes)]
    env.close()
    return task_report(policy, task_id, variations, results, commit, out)


_worker: dict = {}


SINGLE_THREAD_ENV = {"LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
"""One core per process when several evaluate: lavapipe, OpenMP and OpenBLAS otherwise each spread over every core
and the processes thrash (as in ``sugar-bc collect``; OpenBLAS's threads cost a two-worker evaluation ~8%).
Rendering gives the same pixels with any thread count, and OpenBLAS the same products."""


TEXT_STATES_WAIT_S = 300.0
"""How long a spawned worker waits for the instructions' text states before it builds its own text encoder."""


def _init_worker(policy_dir: str, device: str, text_states) -> None:
    import torch

    from sugar_policy.model.text import HandedOverTextEncoder

    for key, value in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(key, value)

    torch.set_num_threads(1)  # as the parent: the policy's arithmetic must not depend on --workers
    deferred = contextlib.ExitStack()  # held for the process's life: its exit frees what the closes leave
    deferred.enter_context(collection_deferred())
    policy = SugarPolicy.from_pretrained(policy_dir, device)
    policy.attach_text_encoder(HandedOverTextEncoder(policy.text_config, policy.config.text_dim,
                                                     lambda: _received_text_states(text_states)))
    _worker.update(policy=policy, envs={}, deferred=deferred)


def _received_text_states(text_states) -> dict | None:
    import queue

    import torch

    try:
        states = text_states.get(timeout=TEXT_STATES_WAIT_S)
    except queue.Empty:
        return None
    return None if states is None else {text: torch.from_numpy(array) for text, array in states.items()}


def text_states_queue(context):
    """The queue that hands the instructions' text states to the spawned workers. A worker that never runs an
    episode never reads its copy (about 20 kB per instruction), and a process exits only once its queue's data is
    in the pipe, which a full pipe never takes: this process does not wait for that at exit."""
    text_states = context.Queue()
    text_states.cancel_join_thread()
    return text_states


def _hand_over_text_states(policy: SugarPolicy, jobs: list[tuple], text_states, receivers: int) -> None:
    """Encode every job's instruction here, where the text encoder is needed anyway, and hand the states to the
    ``receivers`` spawned workers, which then never build one (the same encoder on one thread: the same states).
    They get None if encoding fails, and build their own."""
    from sugar_envs.registry import get_task

    states = None
    try:
        texts = sorted({get_task(task).instructions(variation)[0] for task, _, variation, *_ in jobs})
        states = {text: state.numpy() for text, state in policy.text_encoder.states(texts).items()}
    finally:
        for _ in range(receivers):
            text_states.put(states)


def _episode_job(task_id: str, episode_seed: int, variation: int, record: bool, out: str | None) -> dict:
    envs, policy = _worker["envs"], _worker["policy"]
    for key in [key for key in envs if key[0] != task_id]:  # a process never comes back to a task it has left
        envs.pop(key).close()
    key = (task_id, record)
    if key not in envs:
        envs[key] = policy.env_options.make(task_id, render_mode="rgb_array" if record else None)
    return run_episode(policy, envs[key], task_id, episode_seed, variation, record, Path(out) if out else None)


def _keyed_episode_job(job: tuple) -> tuple[tuple[str, int], dict]:
    return job[:2], _episode_job(*job)


def episode_order(jobs: list[tuple], episode_cost: dict[str, float] | None = None) -> list[tuple]:
    """The order the processes take episodes in, one at a time: every task's episodes together, the costliest task
    first (``episode_cost[task]`` per episode, default 1). Taking one episode at a time, no process idles longer
    than one episode at the end; with a task's episodes together, a process that moves on to the next task never
    needs the last one's env again (building a task's env costs ~0.1 s once a process has built one)."""
    cost = episode_cost or {}
    return sorted(jobs, key=lambda job: -cost.get(job[0], 1.0))  # stable: a task's episodes stay together


class _JobQueue:
    """Episodes handed out one at a time to this process and to the feeder thread; ``stop`` hands out no more."""

    def __init__(self, jobs: list[tuple]):
        self._jobs, self._lock, self._stopped = iter(jobs), threading.Lock(), False

    def take(self) -> tuple | None:
        with self._lock:
            return None if self._stopped else next(self._jobs, None)

    def stop(self) -> None:
        with self._lock:
            self._stopped = True


class _Feeder(threading.Thread):
    """Keeps ``in_flight`` episodes submitted to the pool until the queue is empty; results and the first error
    are kept for the main thread."""

    def __init__(self, pool, queue: _JobQueue, in_flight: int, bar):
        super().__init__(daemon=True)
        self.pool, self.queue, self.in_flight, self.bar = pool, queue, in_flight, bar
        self.results: list = []
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            flying = set()
            while True:
                while len(flying) < self.in_flight and (job := self.queue.take()) is not None:
                    flying.add(self.pool.submit(_keyed_episode_job, job))
                if not flying:
                    return
                done, flying = wait(flying, return_when=FIRST_COMPLETED)
                for future in done:
                    self.results.append(future.result())
                    self.bar.update(1)
        except BaseException as error:  # noqa: BLE001  (re-raised in the main thread)
            self.queue.stop()
            self.error = error


@contextlib.contextmanager
def _single_threaded_env():
    """``SINGLE_THREAD_ENV`` (where unset) for the spawned workers, and for this process's renderer unless it
    started earlier (its thread count is then fixed) and its OpenBLAS (already loaded, so limited at run time);
    the previous values come back afterwards."""
    from threadpoolctl import threadpool_limits

    saved = {key: os.environ.get(key) for key in SINGLE_THREAD_ENV}
    for key, value in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(key, value)
    try:
        with threadpool_limits(limits=int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas"):  # numpy's, loaded
            yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _run_here(job: tuple, bar) -> tuple[tuple[str, int], dict]:
    result = _keyed_episode_job(job)
    bar.update(1)
    return result


def _run_jobs(jobs: list[tuple], workers: int, policy: SugarPolicy, bar):
    """Yield every episode's keyed result. This process takes episodes itself while ``workers - 1`` spawned
    processes start up and take the others: a spawned worker needs seconds (imports, policy, text encoder) before
    its first episode, time in which this process, which already holds the policy, would otherwise idle."""
    queue = _JobQueue(jobs)
    if workers == 1:
        while (job := queue.take()) is not None:
            yield _run_here(job, bar)
        return
    context = multiprocessing.get_context("spawn")  # a fork of a process with a simulator hangs
    text_states = text_states_queue(context)
    with _single_threaded_env(), ProcessPoolExecutor(
            workers - 1, mp_context=context, initializer=_init_worker,
            initargs=(str(policy.source), str(next(policy.parameters()).device), text_states)) as pool:
        # two per worker: its next episode already waits in the pool when one ends, so a worker never waits for
        # this feeder thread, which shares the GIL with this process's own episode (30-40 ms an episode otherwise)
        feeder = _Feeder(pool, queue, 2 * (workers - 1), bar)
        feeder.start()
        try:
            _hand_over_text_states(policy, jobs, text_states, workers - 1)  # while the workers start
            while feeder.error is None and (job := queue.take()) is not None:
                yield _run_here(job, bar)
        except BaseException:
            queue.stop()  # the spawned workers finish what they hold and take nothing more
            raise
        finally:
            feeder.join()
    if feeder.error is not None:
        raise feeder.error
    yield from feeder.results


def evaluate_tasks(policy: SugarPolicy, tasks: list[str], episodes: int, seed: int,
                   variations: dict[str, list[int]], record: int = 0, out: Path | None = None,
                   commit: str = "unknown", workers: int = 1) -> list[dict]:
    """Every task's ``evaluate_task`` report, the episodes spread over ``workers`` processes: this one and
    ``workers - 1`` spawned ones (each loads the policy from its saved directory); every process keeps the env of
    the task it is on and closes it when it moves on. Episodes depend only on their seed, and the policy runs on one
    thread in every process, so the results are those of ``workers=1``, episode by episode."""
    import torch
    from tqdm import tqdm

    if episodes < 1 or record < 0 or workers < 1:
        raise ValueError(f"episodes and workers must be >= 1 and record >= 0, got {episodes}, {workers}, {record}")
    torch.set_num_threads(1)
    jobs = [(task, seed + i, variations[task][i % len(variations[task])], i < record, str(out) if out else None)
            for task in tasks for i in range(episodes)]
    bar = tqdm(total=len(jobs), desc="eval", unit="episode")
    # an episode that fails runs to the task's keystep limit: the limit is the best cost guess before running
    limits = {task: source.keystep_limit for task, source in task_sources().items()}
    jobs = episode_order(jobs, limits) if workers > 1 else jobs
    if workers > 1 and policy.source is None:
        raise ValueError("evaluating with workers > 1 needs a saved policy (its directory is what workers load)")
    results: dict[tuple[str, int], dict] = {}
    _worker.update(policy=policy, envs={})
    with collection_deferred():  # one collection for all the envs this process closes
        try:
            results.update(_run_jobs(jobs, workers, policy, bar))
        finally:
            for env in _worker["envs"].values():
                env.close()
            _worker.clear()
    bar.close()
    return [task_report(policy, task, variations[task], [results[(task, seed + i)] for i in range(episodes)],
                        commit, out) for task in tasks]


def _save_strip(frames: list[np.ndarray], path: Path, title: str) -> None:
    """One row per keystep of the three camera images."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(frames), 1, figsize=(7.5, 2.6 * len(frames)), squeeze=False)
    for t, (ax, frame) in enumerate(zip(axes[:, 0], frames, strict=True)):
        ax.imshow(frame)
        ax.set_axis_off()
        ax.set_title("after reset" if t == 0 else f"after keystep {t}", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def format_table(reports: list[dict]) -> str:
    lines = [f"{'task':<24} {'success':>8} {'95% CI':>15} {'episodes':>9}"]
    for r in reports:
        lines.append(f"{r['task']:<24} {100 * r['success_rate']:>7.1f}% "
                     f"[{100 * r['ci95'][0]:>5.1f}, {100 * r['ci95'][1]:>5.1f}] {r['episodes']:>9}")
    if len(reports) > 1:
        mean = np.mean([r["success_rate"] for r in reports])
        lines.append(f"{'mean':<24} {100 * mean:>7.1f}%")
    return "\n".join(lines)
