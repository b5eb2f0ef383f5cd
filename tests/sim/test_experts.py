"""Scripted experts succeed: >= 48/50 seeds on variation 0, >= 90% over all variations, and >= 90% on a seed
range that no other test, demo or benchmark uses (slow)."""

import gymnasium
import pytest

pytest.importorskip("sapien")

import sugar_envs  # noqa: E402
from sugar_envs.rollout import run_expert  # noqa: E402

pytestmark = [pytest.mark.sim, pytest.mark.slow]
SEEDS = range(50)
UNSEEN_SEEDS = range(70_000, 70_050)
"""Seeds nothing else in the repository runs (tests, demos and benchmarks use seeds below 50 000)."""


@pytest.mark.parametrize("task_id", sugar_envs.task_ids())
def test_expert_success_rates(task_id):
    env = gymnasium.make(task_id)
    variations = env.unwrapped.spec_task.num_variations
    first = sum(run_expert(env, seed, 0).success for seed in SEEDS)
    episodes = max(50, 5 * variations)
    mixed = sum(run_expert(env, 1000 + i, i % variations).success for i in range(episodes))
    unseen = sum(run_expert(env, seed, 0).success for seed in UNSEEN_SEEDS)
    env.close()
    print(f"{task_id}: variation 0 {first}/{len(SEEDS)}, all variations {mixed}/{episodes}, "
          f"unseen seeds {unseen}/{len(UNSEEN_SEEDS)}")
    assert first >= 48, f"{task_id}: expert solved {first}/50 seeds of variation 0"
    assert mixed >= 0.9 * episodes, f"{task_id}: expert solved {mixed}/{episodes} over all variations"
    assert unseen >= 0.9 * len(UNSEEN_SEEDS), f"{task_id}: expert solved {unseen}/50 unseen seeds"
