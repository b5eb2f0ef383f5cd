"""The fusion gives bit-identical clouds to the earlier voxel selection on every task's recorded camera points."""

import numpy as np
import pytest

pytest.importorskip("sapien")

import sugar_envs  # noqa: E402
from sugar_envs.fusion import voxel_first_indices_by_rows  # noqa: E402
from sugar_envs.options import EnvOptions  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("task_id", sugar_envs.task_ids())
def test_fused_clouds_equal_those_of_the_row_wise_voxel_selection(task_id):
    env = EnvOptions().make(task_id)
    obs, _ = env.reset(seed=0)
    raw = env.unwrapped.camera_points()
    assert raw[0].shape[0] == 3 * 128 * 128 and raw[1].dtype == np.uint8
    fast, reference = env.unwrapped.fuse(*raw), env.unwrapped.fuse(*raw, voxel_indices=voxel_first_indices_by_rows)
    env.close()
    for name in ("xyz", "rgb", "instance_id"):
        assert np.array_equal(getattr(fast, name), getattr(reference, name)), name
    assert np.array_equal(np.concatenate([fast.xyz, fast.rgb], axis=1), obs["pointcloud"])  # the same render
