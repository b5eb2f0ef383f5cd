"""Writing the Panda's drive targets straight to SAPIEN's joints gives the episodes of ManiSkill's controller, bit
for bit, on every task."""

import numpy as np
import pytest

pytest.importorskip("sapien")

import sugar_envs  # noqa: E402
from sugar_envs import keystep_env  # noqa: E402
from sugar_envs.options import EnvOptions  # noqa: E402
from sugar_envs.rollout import run_expert  # noqa: E402

pytestmark = pytest.mark.sim


def expert_episodes(task_id: str, seeds: tuple[int, ...]) -> list:
    env = EnvOptions().make(task_id)
    episodes = []
    for seed in seeds:
        rollout = run_expert(env, seed)
        episodes.append((rollout, env.unwrapped._qpos(), env.unwrapped._drive is not None))
    env.close()
    return episodes


@pytest.mark.parametrize("task_id", sugar_envs.task_ids())
def test_direct_drive_gives_the_episodes_of_maniskills_controller(task_id, monkeypatch):
    seeds = (5, 6)  # the second episode runs in a rebuilt scene, with new joints
    direct = expert_episodes(task_id, seeds)
    monkeypatch.setattr(keystep_env, "DirectDrive", lambda task: None)
    controller = expert_episodes(task_id, seeds)
    for (ours, our_qpos, drove), (theirs, their_qpos, other_drove) in zip(direct, controller, strict=True):
        assert drove and not other_drove
        assert len(ours.observations) == len(theirs.observations) > 1
        for a, b in zip(ours.observations, theirs.observations, strict=True):
            for key in ("pointcloud", "instance_id", "gripper_pose", "gripper_open"):
                assert np.array_equal(a[key], b[key]), key
        assert np.array_equal(our_qpos, their_qpos)
        assert ours.info["success"] == theirs.info["success"]
        assert ours.info["low_level_steps"] == theirs.info["low_level_steps"]
