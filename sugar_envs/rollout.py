"""One scripted-expert episode through a keystep env: the loop the CLI demo, the benchmarks, the tests and demo
collection share."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sugar_envs.keystep_env import StepTiming


@dataclass(frozen=True)
class ExpertRollout:
    """What ``run_expert`` saw."""

    observations: list[dict]
    """The observation after reset, then one after each keystep."""
    actions: list[np.ndarray]
    """The expert's keystep actions that were stepped, (8,) float32 each."""
    info: dict
    """``info`` of the last step (of the reset when the expert gave no action)."""
    terminated: bool
    """Whether the last step ended the episode on success."""
    truncated: bool
    """Whether the last step reached the keystep limit."""
    reset_timing: StepTiming
    """Wall-clock split of the reset (only ``observe``)."""
    step_timings: list[StepTiming]
    """Wall-clock split of each keystep into plan, execute and observe."""
    seconds: float
    """Wall-clock seconds of the whole episode, reset included."""

    @property
    def success(self) -> bool:
        return bool(self.info["success"])

    @property
    def keysteps(self) -> int:
        return len(self.actions)

    @property
    def plan_s(self) -> float:
        return sum(timing.plan for timing in self.step_timings)

    @property
    def execute_s(self) -> float:
        return sum(timing.execute for timing in self.step_timings)

    @property
    def observe_s(self) -> float:
        """Rendering and fusion seconds of every observation, the reset's included."""
        return self.reset_timing.observe + sum(timing.observe for timing in self.step_timings)


def run_expert(env, seed: int, variation: int = 0) -> ExpertRollout:
    """Reset ``env`` (made with ``gymnasium.make``) to ``seed`` and ``variation`` and step the scripted expert's
    keysteps until the episode terminates or is truncated, or the expert has no more."""
    start = time.perf_counter()
    obs, info = env.reset(seed=seed, options={"variation": variation})
    reset_timing = env.unwrapped.timing
    observations, actions, timings = [obs], [], []
    terminated = truncated = False
    for action in env.unwrapped.expert_keysteps():
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(np.asarray(action, np.float32))
        timings.append(env.unwrapped.timing)
        if terminated or truncated:
            break
    return ExpertRollout(observations, actions, info, bool(terminated), bool(truncated), reset_timing, timings,
                         time.perf_counter() - start)
