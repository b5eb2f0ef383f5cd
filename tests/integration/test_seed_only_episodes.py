"""Episodes depend only on their seed, through the tools: demos collected by one worker, by two, and by a resumed
collection hold identical arrays; per-episode evaluation results do not change when the episode range is split
or reordered."""

import os

import numpy as np
import pytest

pytest.importorskip("sapien")

from sugar_envs.options import EnvOptions  # noqa: E402
from sugar_policy.bc.collect import CollectConfig, collect  # noqa: E402
from sugar_policy.bc.demo_format import DemoFile, demo_path  # noqa: E402
from sugar_policy.bc.evaluate import evaluate_task, evaluate_tasks  # noqa: E402
from sugar_policy.model.config import PRESETS, TextConfig  # noqa: E402
from sugar_policy.model.policy import SugarPolicy  # noqa: E402

pytestmark = pytest.mark.sim
TASK = "SugarPickLift-v0"
FIELDS = ("xyz", "rgb", "instance_id", "gripper", "actions")


def episodes(directory) -> dict:
    with DemoFile(demo_path(directory, TASK)) as demo:
        return {seed: demo.episode(seed) for seed in demo.seeds}


def test_one_worker_two_workers_and_a_resumed_collection_agree(tmp_path):
    collect(CollectConfig(tasks=(TASK,), demos=4, out=str(tmp_path / "one"), workers=1))
    collect(CollectConfig(tasks=(TASK,), demos=4, out=str(tmp_path / "two"), workers=2))
    collect(CollectConfig(tasks=(TASK,), demos=2, out=str(tmp_path / "resumed"), workers=1))
    collect(CollectConfig(tasks=(TASK,), demos=4, out=str(tmp_path / "resumed"), workers=1))
    one, two, resumed = (episodes(tmp_path / name) for name in ("one", "two", "resumed"))
    assert one.keys() == two.keys() == resumed.keys() and len(one) == 4
    for seed, episode in one.items():
        for other, label in ((two[seed], "two workers"), (resumed[seed], "resumed")):
            for name in FIELDS:
                assert np.array_equal(getattr(episode, name), getattr(other, name)), f"seed {seed}: {name}, {label}"


def test_evaluation_results_do_not_depend_on_episode_order():
    task = "SugarReachTarget-v0"
    policy = SugarPolicy(PRESETS["cpu"], TextConfig(), EnvOptions(), (task,)).eval()
    whole = evaluate_task(policy, task, 3, 200, [0])["results"]
    last = evaluate_task(policy, task, 1, 202, [0])["results"]
    first = evaluate_task(policy, task, 2, 200, [0])["results"]
    assert first + last == whole


def test_eval_with_two_workers_gives_the_results_of_one(tmp_path):
    tasks = ["SugarReachTarget-v0", "SugarPushButton-v0"]
    policy = SugarPolicy(PRESETS["cpu"], TextConfig(), EnvOptions(), tuple(tasks)).eval()
    policy = SugarPolicy.from_pretrained(policy.save_pretrained(tmp_path / "policy"))
    variations = {task: [0] for task in tasks}
    one = evaluate_tasks(policy, tasks, 3, 200, variations, workers=1)
    two = evaluate_tasks(policy, tasks, 3, 200, variations, workers=2, out=tmp_path / "eval")
    for a, b in zip(one, two, strict=True):
        assert a["results"] == b["results"] and a["task"] == b["task"] and a["seeds"] == [200, 201, 202]
    assert (tmp_path / "eval" / "SugarPushButton-v0.json").exists()


def test_a_spawned_worker_runs_on_the_handed_over_instruction_states_without_a_text_encoder(tmp_path, monkeypatch):
    import multiprocessing

    import torch

    from sugar_policy.bc import evaluate

    for key in evaluate.SINGLE_THREAD_ENV:  # monkeypatch undoes what the worker's start sets
        if key in os.environ:
            monkeypatch.setenv(key, os.environ[key])
        else:
            monkeypatch.delenv(key, raising=False)
    threads = torch.get_num_threads()

    task = "SugarReachTarget-v0"
    policy = SugarPolicy(PRESETS["cpu"], TextConfig(), EnvOptions(), (task,)).eval()
    policy = SugarPolicy.from_pretrained(policy.save_pretrained(tmp_path / "policy"))
    text_states = evaluate.text_states_queue(multiprocessing.get_context("spawn"))
    saved = dict(evaluate._worker)
    try:
        torch.set_num_threads(1)  # as every evaluating process runs the policy (and as the worker below will)
        evaluate._hand_over_text_states(policy, [(task, 200, 0, False, None), (task, 201, 0, False, None)],
                                        text_states, 1)
        reference = evaluate_task(policy, task, 1, 200, [0])["results"][0]
        evaluate._init_worker(str(policy.source), "cpu", text_states)
        result = evaluate._episode_job(task, 200, 0, False, None)
        worker_encoder = evaluate._worker["policy"].text_encoder
        assert worker_encoder._inner is None  # every instruction came with the hand-over
        assert result == reference
    finally:
        for env in evaluate._worker.get("envs", {}).values():
            env.close()
        if (deferred := evaluate._worker.pop("deferred", None)) is not None:  # absent if the start never ran
            deferred.close()
        evaluate._worker.clear()
        evaluate._worker.update(saved)
        torch.set_num_threads(threads)


def test_text_states_that_no_worker_reads_do_not_keep_the_process_from_exiting():
    import subprocess
    import sys

    code = ("import multiprocessing, numpy as np\n"
            "from sugar_policy.bc.evaluate import text_states_queue\n"
            "if __name__ == '__main__':\n"
            "    queue = text_states_queue(multiprocessing.get_context('spawn'))\n"
            "    queue.put({f'text {i}': np.zeros((16, 384), np.float32) for i in range(20)})\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr


def test_episodes_are_taken_a_task_at_a_time_costliest_task_first():
    from sugar_policy.bc.evaluate import episode_order

    jobs = [(task, 200 + i, 0, False, None) for task in "abc" for i in range(3)]
    order = episode_order(jobs, {"a": 1.0, "b": 5.0, "c": 2.0})
    assert [job[0] for job in order] == list("bbbcccaaa")
    assert [job[1] for job in order] == [200, 201, 202] * 3
    assert episode_order(jobs) == jobs


def test_a_process_closes_the_env_of_a_task_it_has_left(monkeypatch):
    from types import SimpleNamespace

    from sugar_policy.bc import evaluate

    made, closed = [], []

    def make(task_id, render_mode=None):
        made.append((task_id, render_mode))
        return SimpleNamespace(close=lambda: closed.append((task_id, render_mode)))

    monkeypatch.setattr(evaluate, "run_episode", lambda policy, env, task_id, seed, *rest: {"seed": seed})
    monkeypatch.setitem(evaluate._worker, "policy", SimpleNamespace(env_options=SimpleNamespace(make=make)))
    monkeypatch.setitem(evaluate._worker, "envs", {})
    for task, seed, record in (("a", 0, True), ("a", 1, False), ("a", 2, False), ("b", 0, False)):
        evaluate._episode_job(task, seed, 0, record, None)
        if task == "a":
            assert not closed
    assert made == [("a", "rgb_array"), ("a", None), ("b", None)]
    assert sorted(closed, key=str) == [("a", "rgb_array"), ("a", None)]
    assert list(evaluate._worker["envs"]) == [("b", False)]


@pytest.mark.parametrize("bad_first", [True, False])
def test_a_failing_episode_stops_the_evaluation_with_its_error_whichever_process_runs_it(tmp_path, bad_first):
    tasks = ["SugarReachTarget-v0"]
    policy = SugarPolicy(PRESETS["cpu"], TextConfig(), EnvOptions(), tuple(tasks)).eval()
    policy = SugarPolicy.from_pretrained(policy.save_pretrained(tmp_path / "policy"))
    order = ["SugarNoSuchTask-v0", *tasks] if bad_first else [*tasks, "SugarNoSuchTask-v0"]
    with pytest.raises(Exception, match="NoSuchTask"):
        evaluate_tasks(policy, order, 2, 200, {task: [0] for task in order}, workers=2)


def test_evaluating_processes_get_one_thread_each_and_the_caller_gets_its_settings_back(monkeypatch):
    from threadpoolctl import threadpool_info

    from sugar_policy.bc.evaluate import SINGLE_THREAD_ENV, _single_threaded_env

    def blas_threads() -> list[int]:
        return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]

    monkeypatch.setenv("OMP_NUM_THREADS", "2")  # a user's choice is kept
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    before = blas_threads()
    with _single_threaded_env():
        assert os.environ["LP_NUM_THREADS"] == os.environ["OPENBLAS_NUM_THREADS"] == "1"
        assert os.environ["OMP_NUM_THREADS"] == "2"
        assert blas_threads() and set(blas_threads()) == {1}  # numpy's, already loaded in this process
    assert blas_threads() == before
    assert os.environ["OMP_NUM_THREADS"] == "2" and "LP_NUM_THREADS" not in os.environ
    assert set(SINGLE_THREAD_ENV) == {"LP_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"}
