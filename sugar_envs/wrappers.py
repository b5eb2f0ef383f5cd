"""Wrappers for libraries with narrower space support than Gymnasium.

``make_sb3_env(task_id)`` gives a Stable-Baselines3-compatible view of a keystep env: the text instruction is
dropped from the observation (it stays in ``info["instruction"]``), the point cloud is flattened to
(6N,) and the action is rescaled to [-1, 1] (SB3 assumes symmetric, normalised actions).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation, RescaleAction

from sugar_envs.options import EnvOptions


class EpisodeGuard(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Refuses ``step`` once the episode has been truncated, until ``reset``: without it, Gymnasium's ``TimeLimit``
    lets a truncated episode go on (the env refuses a terminated one itself, not knowing the limit).
    ``gymnasium.make`` puts it outside ``TimeLimit`` for every task."""

    def __init__(self, env: gymnasium.Env):
        gymnasium.utils.RecordConstructorArgs.__init__(self)
        gymnasium.Wrapper.__init__(self, env)
        self._over: str | None = None

    def reset(self, **kwargs):
        self._over = None
        return self.env.reset(**kwargs)

    def step(self, action):
        if self._over is not None:
            raise RuntimeError(f"{self.spec.id if self.spec else 'env'}: {self._over}; call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        if truncated and not terminated:  # a terminated episode is refused by the env itself
            self._over = "the episode was truncated at its keystep limit"
        return obs, reward, terminated, truncated, info


class SB3Observation(gymnasium.ObservationWrapper):
    """Drops ``instruction`` and flattens ``pointcloud`` (N, 6) -> (6N,), point-major (x y z r g b per point)."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        source = env.observation_space
        cloud = source["pointcloud"]
        self.observation_space = spaces.Dict(
            {
                "pointcloud": spaces.Box(cloud.low.reshape(-1), cloud.high.reshape(-1), dtype=np.float32),
                **{k: v for k, v in source.spaces.items() if k not in ("pointcloud", "instruction")},
            }
        )

    def observation(self, observation: dict) -> dict:
        out = {k: v for k, v in observation.items() if k != "instruction"}
        out["pointcloud"] = observation["pointcloud"].reshape(-1)
        return out


def make_sb3_env(task_id: str, options: EnvOptions | None = None, flatten: bool = False,
                 **gymnasium_kwargs) -> gymnasium.Env:
    """``options.make(task_id, **gymnasium_kwargs)`` wrapped for Stable-Baselines3; ``flatten=True`` turns the
    observation into one float Box (every entry but the instruction, keys in sorted order), which ``MlpPolicy``
    takes."""
    env = SB3Observation((options or EnvOptions()).make(task_id, **gymnasium_kwargs))
    if flatten:
        env = FlattenObservation(env)
    shape = env.action_space.shape
    return RescaleAction(env, np.full(shape, -1.0, np.float32), np.full(shape, 1.0, np.float32))
