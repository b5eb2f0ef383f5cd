"""Every registered task passes the env checkers and the contract; the list comes from the registry."""

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest

pytest.importorskip("sapien")

from gymnasium.utils.env_checker import check_env as gymnasium_check_env  # noqa: E402
from stable_baselines3.common.env_checker import check_env as sb3_check_env  # noqa: E402

import sugar_envs  # noqa: E402
from sugar_envs.rollout import run_expert  # noqa: E402
from sugar_envs.wrappers import make_sb3_env  # noqa: E402

pytestmark = pytest.mark.sim
TASK_IDS = sugar_envs.task_ids()


@pytest.fixture(scope="module", params=TASK_IDS)
def env(request):
    env = gymnasium.make(request.param)
    yield env
    env.close()


def test_gymnasium_check_env_passes_without_unexpected_warnings(env):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # expected: the action is a world-frame pose in metres, deliberately not rescaled to [-1, 1]
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        gymnasium_check_env(env.unwrapped, skip_render_check=True)


def test_observations_are_in_the_space_after_reset_and_step(env):
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info["instruction"] == obs["instruction"] == info["instructions"][0]
    assert obs["keystep"][0] == 0 and obs["gripper_open"][0] == 1.0
    obs, reward, terminated, truncated, info = env.step(env.unwrapped.expert_keysteps()[0])
    assert env.observation_space.contains(obs)
    assert obs["keystep"][0] == 1
    assert {"planner_status", "position_error", "attempts", "low_level_steps"} <= set(info)


def test_same_seed_same_observation_other_seed_other_scene(env):
    first, _ = env.reset(seed=11)
    again, _ = env.reset(seed=11)
    other, _ = env.reset(seed=12)
    for key in ("pointcloud", "instance_id", "gripper_pose"):
        assert np.array_equal(first[key], again[key]), key
    assert not np.array_equal(first["pointcloud"], other["pointcloud"])


def test_same_seed_same_step_result(env):
    results = []
    for _ in range(2):
        env.reset(seed=5)
        obs, _, _, _, info = env.step(env.unwrapped.expert_keysteps()[0])
        results.append((obs["pointcloud"], info["low_level_steps"], info["position_error"]))
    assert np.array_equal(results[0][0], results[1][0]) and results[0][1:] == results[1][1:]


def test_nan_action_raises(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0, 0.2, 0, 1, 0, 0, 1], np.float32))


def test_out_of_reach_pose_keeps_the_arm_and_reports_why(env):
    obs, _ = env.reset(seed=0)
    far = np.array([1.5, 1.5, 0.3, 0, 1, 0, 0, 1], np.float32)  # 2 m from the base
    obs2, reward, terminated, truncated, info = env.step(far)
    assert reward == 0 and not terminated
    assert info["planner_status"].startswith("out of reach")
    assert info["low_level_steps"] == 0 and info["attempts"] == 1
    assert np.allclose(obs2["gripper_pose"], obs["gripper_pose"], atol=1e-3)


def test_unplannable_pose_in_reach_is_retried_and_reported(env):
    obs, _ = env.reset(seed=0)
    below_table = np.array([0.0, 0.0, -0.3, 0, 1, 0, 0, 1], np.float32)  # in reach, inside the table
    obs2, reward, terminated, truncated, info = env.step(below_table)
    assert not terminated
    assert info["attempts"] == env.unwrapped.max_retries
    assert info["position_error"] > env.unwrapped.retry_tolerance
    assert "screw" in info["planner_status"] and "rrt" in info["planner_status"]


def test_variation_changes_the_instruction_and_bad_variations_raise(env):
    spec = env.unwrapped.spec_task
    last = spec.num_variations - 1
    _, info = env.reset(seed=0, options={"variation": last})
    assert info["variation"] == last
    if spec.num_variations > 1:
        _, info0 = env.reset(seed=0, options={"variation": 0})
        assert info0["instruction"] != info["instruction"]
    with pytest.raises(ValueError, match="variation"):
        env.reset(seed=0, options={"variation": spec.num_variations})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"varation": 0})


def test_episode_truncates_at_the_keystep_limit(env):
    env.reset(seed=0)
    hold = np.concatenate([env.unwrapped.task.tcp_position(), [0, 1, 0, 0], [1]]).astype(np.float32)
    limit = env.spec.max_episode_steps
    for step in range(limit):
        _, _, terminated, truncated, _ = env.step(hold)
        assert not terminated
        assert truncated == (step == limit - 1)


def test_expert_solves_two_seeds(env):
    for seed in (100, 101):
        rollout = run_expert(env, seed)
        assert rollout.terminated and rollout.success, (seed, rollout.info)
        assert len(rollout.observations) == rollout.keysteps + 1 == len(rollout.step_timings) + 1
        assert all(a.dtype == np.float32 and a.shape == (8,) for a in rollout.actions)
        assert rollout.seconds >= rollout.plan_s + rollout.execute_s + rollout.observe_s > 0


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_sb3_check_env_passes_through_the_wrapper(task_id):
    env = make_sb3_env(task_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(env, warn=True)
    env.close()


def test_make_with_module_prefix_works_without_prior_import():
    code = ("import gymnasium; env = gymnasium.make('sugar_envs:SugarReachTarget-v0'); "
            "obs, info = env.reset(seed=0); print(obs['pointcloud'].shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "(4096, 6)" in out.stdout
