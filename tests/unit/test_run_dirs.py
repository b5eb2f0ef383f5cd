"""Run directories never dead-end: checks before writing, unfinished runs restart, moved runs resume, corrupt
checkpoints are named, metrics have one row per step. Synthetic demos, no simulator."""

import csv
import shutil

import pytest

from sugar_policy.bc.demo_format import consolidate, file_metadata, write_part
from sugar_policy.bc.train import TrainConfig, train
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.model.pretrained import RunLayout
from sugar_policy.trainer import OptimConfig, TrainerConfig
from tests.unit.test_demo_format import OPTIONS, TASK, make_episode


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    directory = tmp_path_factory.mktemp("demos")
    meta = file_metadata(TASK, OPTIONS, "0.1.0", "abc")
    for seed in (0, 1):
        write_part(directory, TASK, meta, make_episode(seed, steps=2, n=64))
    consolidate(directory, TASK, meta)
    return directory


def config(data, out, steps=4, save_every=2, **overrides):
    trainer = TrainerConfig(steps=steps, batch_size=2, log_every=1, save_every=save_every, seed=0, device="cpu",
                            optim=OptimConfig(warmup_steps=1))
    return TrainConfig(**{"tasks": (TASK,), "out": str(out), "demos": 2, "data": str(data), "trainer": trainer,
                          **overrides})


def logged_steps(run) -> list[int]:
    with open(RunLayout(run).metrics, newline="") as handle:
        return [int(row["step"]) for row in csv.DictReader(handle)]


def test_a_run_killed_before_its_first_checkpoint_restarts_with_or_without_resume(demos, tmp_path):
    run = tmp_path / "run"
    train(config(demos, run))
    layout = RunLayout(run)
    shutil.rmtree(layout.checkpoints)  # as if killed before the first checkpoint: config and metrics only
    train(config(demos, run))
    assert SugarPolicy.from_pretrained(run).step == 4 and logged_steps(run) == [1, 2, 3, 4]
    shutil.rmtree(layout.checkpoints)
    train(config(demos, run), resume=True)
    assert SugarPolicy.from_pretrained(run).step == 4 and logged_steps(run) == [1, 2, 3, 4]


@pytest.mark.parametrize("bad", [dict(init="no/such/policy"), dict(demos=5)])
def test_a_bad_option_found_late_leaves_no_run_directory(demos, tmp_path, bad):
    with pytest.raises((FileNotFoundError, ValueError)):
        train(config(demos, tmp_path / "run", **bad))
    assert not (tmp_path / "run").exists()


def test_a_moved_run_resumes_where_it_is_now(demos, tmp_path):
    train(config(demos, tmp_path / "here"))
    shutil.move(tmp_path / "here", tmp_path / "there")
    train(config(demos, tmp_path / "there", steps=6), resume=True)
    assert SugarPolicy.from_pretrained(tmp_path / "there").step == 6


def test_a_corrupt_checkpoint_is_named_with_the_intact_one_to_use(demos, tmp_path):
    run = tmp_path / "run"
    train(config(demos, run))
    state = RunLayout(run).step_dir(4) / RunLayout.TRAINER_STATE
    state.write_bytes(state.read_bytes()[:100])
    with pytest.raises(RuntimeError, match=r"step_0000004 is unreadable.*candidates: step_0000002"):
        train(config(demos, run, steps=6), resume=True)


def test_resuming_drops_the_rows_logged_after_the_checkpoint(demos, tmp_path):
    run = tmp_path / "run"
    train(config(demos, run, steps=6, save_every=4))
    layout = RunLayout(run)  # as if killed after logging step 6 but before its checkpoint
    shutil.rmtree(layout.step_dir(6))
    layout.mark_latest(layout.step_dir(4))
    train(config(demos, run, steps=6, save_every=4), resume=True)
    assert logged_steps(run) == [1, 2, 3, 4, 5, 6]


def test_seconds_count_on_across_a_resume_and_give_the_run_time(demos, tmp_path):
    run = tmp_path / "run"
    train(config(demos, run, steps=6, save_every=4))
    layout = RunLayout(run)
    shutil.rmtree(layout.step_dir(6))
    layout.mark_latest(layout.step_dir(4))
    with open(layout.metrics, newline="") as handle:
        rows = list(csv.reader(handle))
    rows[4][-1] = "1000.00"  # step 4: as if the first segment had taken 1000 s to get there
    with open(layout.metrics, "w", newline="") as handle:
        csv.writer(handle).writerows(rows)
    train(config(demos, run, steps=6, save_every=4), resume=True)
    with open(layout.metrics, newline="") as handle:
        seconds = [float(row["seconds"]) for row in csv.DictReader(handle)]
    assert seconds[3] == 1000.0
    assert 1000.0 < seconds[4] <= seconds[5] < 1000.0 + 600
    assert layout.training_seconds() == seconds[5]
    assert RunLayout(tmp_path / "none").training_seconds() is None
