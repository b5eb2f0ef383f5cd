"""The episode contract: no step after the episode is over, one rule for out-of-space actions, strict reset
options, and a flat observation for Stable-Baselines3's MlpPolicy."""

import numpy as np
import pytest

pytest.importorskip("sapien")

from sugar_envs.options import EnvOptions  # noqa: E402
from sugar_envs.rollout import run_expert  # noqa: E402
from sugar_envs.wrappers import make_sb3_env  # noqa: E402

pytestmark = pytest.mark.sim
TASK = "SugarPushButton-v0"  # keystep limit 2


@pytest.fixture(scope="module")
def env():
    env = EnvOptions().make(TASK)
    yield env
    env.close()


def hold(env) -> np.ndarray:
    return np.concatenate([env.unwrapped.task.tcp_position(), [0, 1, 0, 0], [1]]).astype(np.float32)


def test_stepping_before_reset_or_after_the_episode_ended_is_an_error(env):
    fresh = EnvOptions().make(TASK)
    with pytest.raises(RuntimeError, match="not been reset"):
        fresh.unwrapped.step(np.zeros(8, np.float32) + [0, 0, 0.3, 0, 1, 0, 0, 1])
    fresh.close()
    env.reset(seed=0)
    for _ in range(env.spec.max_episode_steps):
        _, reward, terminated, truncated, _ = env.step(hold(env))
    assert truncated and not terminated
    with pytest.raises(RuntimeError, match="truncated at its keystep limit; call reset"):
        env.step(hold(env))
    rollout = run_expert(env, 1)
    assert rollout.terminated and rollout.success
    with pytest.raises(RuntimeError, match="terminated"):
        env.step(hold(env))  # no second reward for a finished episode
    with pytest.raises(RuntimeError, match=r"terminated \(success\) at keystep 2"):
        env.unwrapped.step(hold(env))  # the env itself refuses too
    env.reset(seed=2)
    env.step(hold(env))  # a reset starts a new episode


def test_out_of_space_positions_and_openness_are_clipped_and_reported(env):
    env.reset(seed=0)
    _, _, _, _, info = env.step(hold(env))
    assert info["action_clipped"] is False
    high = env.unwrapped.action_space.high
    far = hold(env)
    far[0] = high[0] + 5.0
    _, _, _, _, info = env.step(far)
    assert info["action_clipped"] is True
    env.reset(seed=0)
    wide = hold(env)
    wide[7] = 1.7
    _, _, _, _, info = env.step(wide)
    assert info["action_clipped"] is True and env.unwrapped._gripper_open


def test_a_bool_is_not_a_variation(env):
    with pytest.raises(ValueError, match="variation must be an int"):
        env.reset(seed=0, options={"variation": True})


def test_the_flat_sb3_env_trains_with_ppo_mlp_policy():
    from stable_baselines3 import PPO

    env = make_sb3_env("SugarReachTarget-v0", flatten=True)
    assert len(env.observation_space.shape) == 1 and env.observation_space.shape[0] > 6 * 4096
    model = PPO("MlpPolicy", env, n_steps=4, batch_size=4, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=4)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(env.action_space.dtype))
    env.close()
