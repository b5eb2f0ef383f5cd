"""sugar-bc collect end to end on tiny collections: env -> file -> dataset, resume, interruption, workers."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("mani_skill")

from sugar_envs.options import EnvOptions  # noqa: E402
from sugar_policy.bc import collect as collect_module  # noqa: E402
from sugar_policy.bc.collect import CollectConfig, collect  # noqa: E402
from sugar_policy.bc.dataset import KeystepDataset  # noqa: E402
from sugar_policy.bc.demo_format import DemoFile, WriterLock, demo_path, pending_parts  # noqa: E402
from sugar_policy.cli import main as sugar_bc  # noqa: E402

pytestmark = pytest.mark.sim
REACH, PICK = "SugarReachTarget-v0", "SugarPickLift-v0"


def seeds_in(directory, task):
    with DemoFile(demo_path(directory, task)) as demo:
        return demo.seeds


def test_round_trip_env_to_file_to_dataset(tmp_path):
    assert sugar_bc(["collect", "--tasks", PICK, "--demos", "2", "--variations", "0,3", "--out", str(tmp_path)]) == 0
    with DemoFile(demo_path(tmp_path, PICK)) as demo:
        assert demo.seeds == [0, 1] and demo.metadata["env_options"]["robot_mesh"] == "lowpoly"
        episode = demo.episode(1)
    assert episode.variation == 3 and episode.num_keysteps == 4 and episode.xyz.shape == (5, 4096, 3)
    assert "green" in episode.instruction  # variation 3 = green
    env = EnvOptions().make(PICK)
    env.reset(seed=1, options={"variation": 3})
    expert = np.stack(env.unwrapped.expert_keysteps())
    env.close()
    assert np.allclose(episode.actions, expert)
    data = KeystepDataset(tmp_path, [PICK], num_points=1024, train=False)
    assert len(data) == 8
    sample = data[4 + 2]  # episode seed 1, keystep 2
    assert np.allclose(sample["target"].numpy(), expert[2])
    assert sample["points"].shape == (1024, 6) and sample["points"][:, :3].norm(dim=1).max() <= 1.0 + 1e-5


def test_rerun_resumes_and_skips_what_is_there(tmp_path):
    config = CollectConfig(tasks=(REACH,), demos=2, out=str(tmp_path))
    first = collect(config)[0]
    assert first.new_demos == 2 and seeds_in(tmp_path, REACH) == [0, 1]
    again = collect(CollectConfig(tasks=(REACH,), demos=3, out=str(tmp_path)))[0]
    assert again.new_demos == 1 and again.demos == 3 and seeds_in(tmp_path, REACH) == [0, 1, 2]
    nothing = collect(CollectConfig(tasks=(REACH,), demos=2, out=str(tmp_path)))[0]
    assert nothing.new_demos == 0 and seeds_in(tmp_path, REACH) == [0, 1, 2]  # never deletes demos


def test_failed_expert_episodes_are_skipped_and_counted(tmp_path, monkeypatch):
    real = collect_module.record_episode
    monkeypatch.setattr(collect_module, "record_episode",
                        lambda task, seed, variation, options: None if seed in (1, 2) else real(task, seed, variation,
                                                                                               options))
    report = collect(CollectConfig(tasks=(REACH,), demos=2, out=str(tmp_path)))[0]
    assert report.expert_failures == 2 and seeds_in(tmp_path, REACH) == [0, 3]
    with pytest.raises(RuntimeError, match="expert failed 2 times"):
        collect(CollectConfig(tasks=(REACH,), demos=4, out=str(tmp_path / "b"), max_failures=1))
    assert seeds_in(tmp_path / "b", REACH) == [0, 3]  # what was finished is kept


def test_two_workers_record_the_same_demos_as_one(tmp_path):
    one = collect(CollectConfig(tasks=(REACH,), demos=3, out=str(tmp_path / "one")))[0]
    two = collect(CollectConfig(tasks=(REACH,), demos=3, out=str(tmp_path / "two"), workers=2))[0]
    assert one.demos == two.demos == 3
    with DemoFile(demo_path(tmp_path / "one", REACH)) as a, DemoFile(demo_path(tmp_path / "two", REACH)) as b:
        assert a.seeds == b.seeds
        for seed in a.seeds:
            assert np.array_equal(a.episode(seed).xyz, b.episode(seed).xyz)


def test_a_second_writer_is_refused(tmp_path, capsys):
    with WriterLock(tmp_path, REACH):
        assert sugar_bc(["collect", "--tasks", REACH, "--demos", "1", "--out", str(tmp_path)]) == 2
    assert "another process is writing" in capsys.readouterr().err


@pytest.mark.parametrize("how", ["sigint", "sigkill"])
def test_interrupted_run_keeps_every_finished_episode(tmp_path, how):
    command = [sys.executable, "-m", "sugar_policy.cli", "collect", "--tasks", REACH, "--demos", "200",
               "--out", str(tmp_path)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while len(pending_parts(tmp_path, REACH)) < 3 and time.time() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGINT if how == "sigint" else signal.SIGKILL)
    process.wait(timeout=60)
    if how == "sigint":
        assert process.returncode == 130
        finished = seeds_in(tmp_path, REACH)  # merged into the main file on Ctrl-C
    else:
        finished = sorted(int(p.stem.split("_")[1]) for p in pending_parts(tmp_path, REACH))
        for part in pending_parts(tmp_path, REACH):
            DemoFile(part).close()  # every finished part is a readable file
    assert len(finished) >= 3 and finished == list(range(len(finished)))
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".h5") and "tmp" in p]
    report = collect(CollectConfig(tasks=(REACH,), demos=len(finished) + 2, out=str(tmp_path)))[0]
    assert report.new_demos == 2 and seeds_in(tmp_path, REACH) == list(range(len(finished) + 2))
    assert pending_parts(tmp_path, REACH) == []
