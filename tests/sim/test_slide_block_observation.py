"""SlideBlock's observation drops the table and still shows the target pad and the block with many points
(v0 kept the table to show a 1 mm target, and the block got about 24 of 4096 points)."""

import gymnasium
import numpy as np
import pytest

pytest.importorskip("sapien")

from sugar_envs.fusion import TABLE_TOP_Z  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("seed", [0, 1])
def test_table_dropped_and_target_and_block_seen(seed):
    env = gymnasium.make("SugarSlideBlock-v1")
    obs, _ = env.reset(seed=seed)
    task = env.unwrapped._task
    block, target = int(task.block.per_scene_id[0]), int(task.target.per_scene_id[0])
    margin = env.unwrapped.config.table_margin
    env.close()
    z, ids = obs["pointcloud"][:, 2], obs["instance_id"]
    assert z.min() > TABLE_TOP_Z + margin, "table points reached the cloud"
    assert (ids == block).sum() >= 100
    assert (ids == target).sum() >= 100
    assert np.all(obs["pointcloud"][ids == target, 2] > TABLE_TOP_Z + margin)
