import json

import h5py
import numpy as np
import pytest

from sugar_envs.observation import ObservationConfig
from sugar_envs.options import EnvOptions
from sugar_policy.bc.demo_format import (
    DemoFile,
    DemoFormatError,
    Episode,
    WriterLock,
    consolidate,
    demo_path,
    file_metadata,
    pending_parts,
    write_part,
)

TASK = "SugarPickLift-v0"
OPTIONS = EnvOptions(observation=ObservationConfig(num_points=16))


def make_episode(seed: int, steps: int = 3, n: int = 16) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        seed=seed, variation=seed % 2, instruction="lift the red block", instruction_index=0,
        instructions=("lift the red block", "grasp the red block"),
        xyz=rng.uniform(-0.5, 0.5, (steps + 1, n, 3)).astype(np.float32),
        rgb=rng.integers(0, 256, (steps + 1, n, 3), dtype=np.uint8),
        instance_id=rng.integers(1, 30, (steps + 1, n)).astype(np.int32),
        gripper=rng.normal(size=(steps + 1, 8)).astype(np.float32),
        actions=rng.normal(size=(steps, 8)).astype(np.float32),
    )


def metadata():
    return file_metadata(TASK, OPTIONS, "0.1.0", "abc123")


def test_round_trip_keeps_data_within_the_compact_dtypes(tmp_path):
    episodes = [make_episode(s) for s in (4, 2, 9)]
    for e in episodes:
        write_part(tmp_path, TASK, metadata(), e)
    assert len(pending_parts(tmp_path, TASK)) == 3
    assert consolidate(tmp_path, TASK, metadata()) == 3
    assert pending_parts(tmp_path, TASK) == [] and not (tmp_path / f".{TASK}.parts").exists()
    with DemoFile(demo_path(tmp_path, TASK), task_id=TASK, env_options=OPTIONS) as demo:
        assert demo.seeds == [2, 4, 9] and demo.metadata["git_commit"] == "abc123"
        back = demo.episode(4)
    original = episodes[0]
    assert np.allclose(back.xyz, original.xyz, atol=5e-4)  # float16 storage
    assert back.xyz.dtype == np.float16 and back.instance_id.dtype == np.int16
    assert np.array_equal(back.rgb, original.rgb) and np.array_equal(back.actions, original.actions)
    assert back.instructions == original.instructions and back.variation == 0


def test_consolidate_extends_an_existing_file_and_respects_keep_seeds(tmp_path):
    write_part(tmp_path, TASK, metadata(), make_episode(1))
    consolidate(tmp_path, TASK, metadata())
    created = DemoFile(demo_path(tmp_path, TASK)).metadata["created"]
    for seed in (2, 3):
        write_part(tmp_path, TASK, metadata(), make_episode(seed))
    assert consolidate(tmp_path, TASK, metadata(), keep_seeds={1, 2}) == 2
    with DemoFile(demo_path(tmp_path, TASK)) as demo:
        assert demo.seeds == [1, 2] and demo.metadata["created"] == created


def test_truncated_file_is_refused_with_a_clear_error(tmp_path):
    write_part(tmp_path, TASK, metadata(), make_episode(1))
    consolidate(tmp_path, TASK, metadata())
    path = demo_path(tmp_path, TASK)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoFormatError, match="truncated or corrupt"):
        DemoFile(path)


def test_other_formats_tasks_and_options_are_refused(tmp_path):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(DemoFormatError, match="not a sugar-bench-demos file"):
        DemoFile(foreign)
    write_part(tmp_path, TASK, metadata(), make_episode(1))
    consolidate(tmp_path, TASK, metadata())
    with pytest.raises(DemoFormatError, match="not SugarReachTarget-v0"):
        DemoFile(demo_path(tmp_path, TASK), task_id="SugarReachTarget-v0")
    with pytest.raises(DemoFormatError, match="other env options"):
        DemoFile(demo_path(tmp_path, TASK), env_options=OPTIONS.replace(robot_mesh="full"))
    with h5py.File(demo_path(tmp_path, TASK), "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(DemoFormatError, match="format version 99"):
        DemoFile(demo_path(tmp_path, TASK))


def test_malformed_episodes_are_not_written(tmp_path):
    bad = make_episode(1)
    bad = Episode(**{**bad.__dict__, "actions": bad.actions[:1]})
    with pytest.raises(DemoFormatError, match="has shape"):
        write_part(tmp_path, TASK, metadata(), bad)
    assert pending_parts(tmp_path, TASK) == [] and not list(tmp_path.rglob("*tmp*"))


def test_a_second_writer_is_refused(tmp_path):
    with WriterLock(tmp_path, TASK), pytest.raises(RuntimeError, match="another process is writing"), \
            WriterLock(tmp_path, TASK):
        pass
    with WriterLock(tmp_path, TASK):  # released after the first one
        pass


def test_metadata_records_the_env_options_as_json():
    meta = metadata()
    assert EnvOptions.from_dict(json.loads(meta["env_options"])) == OPTIONS and meta["task_version"] == 0


def test_a_file_of_the_earlier_env_options_json_reads_as_the_same_options(tmp_path):
    earlier = json.dumps({"observation": {"num_points": 16}, "robot_mesh": "lowpoly"}, sort_keys=True)
    write_part(tmp_path, TASK, {**metadata(), "env_options": earlier}, make_episode(0))
    consolidate(tmp_path, TASK, metadata())
    with DemoFile(demo_path(tmp_path, TASK), task_id=TASK, env_options=OPTIONS) as demo:
        assert demo.env_options == OPTIONS and demo.seeds == [0]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the drop this test stages
def test_an_interrupt_dropped_inside_a_callback_is_raised_again():
    import os
    import signal
    import time
    import weakref

    from sugar_policy.bc.collect import InterruptLatch

    class Thing:
        pass

    previous = signal.getsignal(signal.SIGINT)
    with InterruptLatch() as latch:
        latch.check()  # nothing yet
        thing = Thing()
        weakref.finalize(thing, lambda: (os.kill(os.getpid(), signal.SIGINT), time.sleep(1)))
        del thing  # the finaliser's KeyboardInterrupt is printed and dropped by Python
        with pytest.raises(KeyboardInterrupt):
            latch.check()
    assert signal.getsignal(signal.SIGINT) is previous
