import numpy as np
import pytest

from sugar_envs.fusion import crop_mask, fuse_points, sample_fixed, voxel_first_indices, voxel_first_indices_by_rows

BOX = dict(workspace_low=np.array([-1.0, -1.0, -0.1]), workspace_high=np.array([1.0, 1.0, 1.0]))


def fuse(xyz, rgb=None, seg=None, **overrides):
    xyz = np.asarray(xyz, float)
    rgb = np.full((len(xyz), 3), 255, np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    seg = np.ones(len(xyz), np.int32) if seg is None else np.asarray(seg, np.int32)
    options = dict(BOX, num_points=4, voxel_size=0.0, keep_table=False, table_margin=0.005,
                   rng=np.random.default_rng(0))
    options.update(overrides)
    return fuse_points(xyz, rgb, seg, **options)


def test_crop_keeps_only_points_inside_the_box():
    xyz = np.array([[0, 0, 0.5], [2, 0, 0.5], [0, -3, 0.5], [0, 0, 1.5], [1, 1, 1]])
    assert crop_mask(xyz, BOX["workspace_low"], BOX["workspace_high"]).tolist() == [True, False, False, False, True]


def test_points_outside_the_workspace_and_background_are_dropped():
    cloud = fuse([[0, 0, 0.5], [5, 0, 0.5], [0, 0, 0.3]], seg=[3, 3, 0], num_points=2)
    assert np.allclose(cloud.xyz, [[0, 0, 0.5]] * 2)
    assert cloud.instance_id.tolist() == [3, 3]


def test_table_points_are_removed_unless_kept():
    xyz = [[0, 0, 0.0], [0.1, 0, 0.004], [0.2, 0, 0.006], [0.3, 0, 0.2]]
    removed = fuse(xyz, num_points=2)
    assert np.allclose(sorted(removed.xyz[:, 0]), [0.2, 0.3])
    kept = fuse(xyz, keep_table=True, num_points=4)
    assert np.allclose(sorted(kept.xyz[:, 0]), [0.0, 0.1, 0.2, 0.3])


def test_dropped_ids_leave_the_cloud_before_down_sampling():
    xyz = [[0, 0, 0.5], [0.001, 0, 0.5], [0.3, 0, 0.5], [0.6, 0, 0.5]]
    # ids 7 and 8 share a voxel at 1 cm: with 7 dropped the voxel is 8's, not empty
    cloud = fuse(xyz, seg=[7, 8, 9, 7], voxel_size=0.01, num_points=2, drop_ids=[7])
    assert sorted(cloud.instance_id.tolist()) == [8, 9]
    assert np.allclose(sorted(cloud.xyz[:, 0]), [0.001, 0.3])
    assert fuse(xyz, seg=[7, 8, 9, 7], num_points=4, drop_ids=()).instance_id.tolist().count(7) == 2


def test_voxel_downsampling_keeps_one_point_per_voxel():
    xyz = np.array([[0.001, 0.001, 0.1], [0.004, 0.002, 0.101], [0.011, 0.0, 0.1], [0.0, 0.0, 0.2]])
    assert voxel_first_indices(xyz, 0.01).tolist() == [0, 2, 3]
    assert voxel_first_indices(xyz, 0.0).tolist() == [0, 1, 2, 3]
    cloud = fuse(xyz, voxel_size=0.01, num_points=3)
    assert len({tuple(p) for p in cloud.xyz.round(4)}) == 3


def test_fixed_size_sampling_subsets_without_and_pads_with_repeats():
    rng = np.random.default_rng(1)
    subset = sample_fixed(10, 4, rng)
    assert len(subset) == 4 and len(set(subset.tolist())) == 4
    padded = sample_fixed(3, 8, rng)
    assert len(padded) == 8 and set(padded.tolist()) == {0, 1, 2}
    with pytest.raises(ValueError, match="zero points"):
        sample_fixed(0, 8, rng)


def test_fused_cloud_has_contract_dtypes_and_rgb_in_unit_range():
    cloud = fuse([[0, 0, 0.5], [0.2, 0.1, 0.3]], rgb=[[255, 0, 0], [0, 128, 255]], seg=[5, 7], num_points=6)
    assert cloud.xyz.shape == (6, 3) and cloud.xyz.dtype == np.float32
    assert cloud.rgb.dtype == np.float32 and cloud.rgb.min() >= 0 and cloud.rgb.max() <= 1
    assert cloud.instance_id.dtype == np.int32
    red = cloud.instance_id == 5
    assert np.allclose(cloud.rgb[red], [1, 0, 0])


def test_same_rng_seed_gives_same_cloud():
    xyz = np.random.default_rng(0).uniform(-0.5, 0.5, (500, 3)) + [0, 0, 0.6]
    a = fuse(xyz, num_points=64, rng=np.random.default_rng(3))
    b = fuse(xyz, num_points=64, rng=np.random.default_rng(3))
    c = fuse(xyz, num_points=64, rng=np.random.default_rng(4))
    assert np.array_equal(a.xyz, b.xyz) and not np.array_equal(a.xyz, c.xyz)


def test_mismatched_inputs_raise():
    with pytest.raises(ValueError, match="mismatched"):
        fuse_points(np.zeros((3, 3)), np.zeros((2, 3), np.uint8), np.ones(3, np.int32), **BOX, num_points=2,
                    voxel_size=0, keep_table=True, table_margin=0, rng=np.random.default_rng(0))


def test_packed_voxel_keys_keep_the_first_point_of_each_voxel_like_row_unique():
    rng = np.random.default_rng(0)
    for scale, count in ((0.6, 30_000), (5.0, 2_000), (0.01, 500)):
        xyz = rng.uniform(-scale, scale, (count, 3))
        xyz = np.concatenate([xyz, xyz[rng.integers(count, size=count // 3)]])  # repeated points
        assert np.array_equal(voxel_first_indices(xyz, 0.005), voxel_first_indices_by_rows(xyz, 0.005))
    huge = np.array([[0.0, 0.0, 0.0], [1e12, 1e12, 1e12], [0.0, 0.0, 0.001]])  # too many voxels to pack
    assert voxel_first_indices(huge, 0.005).tolist() == [0, 1]
    assert voxel_first_indices(np.zeros((0, 3)), 0.005).tolist() == []


@pytest.mark.parametrize("seed", range(6))
def test_fusion_equals_the_previous_release_on_random_clouds(seed):
    from benchmarks.env_throughput import previous_fusion

    rng = np.random.default_rng(seed)
    count = int(rng.integers(50, 20_000))
    xyz = rng.uniform(-1.3, 1.3, (count, 3)).round(int(rng.integers(2, 5)))  # rounding puts many in one voxel
    rgb = rng.integers(0, 256, (count, 3)).astype(np.uint8)
    seg = rng.integers(0, 5, count).astype(np.int32)
    options = dict(BOX, num_points=int(rng.integers(16, 4096)), voxel_size=[0.0, 0.005, 0.02][seed % 3],
                   keep_table=bool(seed % 2), table_margin=0.005)
    ours = fuse_points(xyz, rgb, seg, rng=np.random.default_rng(seed), **options)
    theirs = previous_fusion(xyz, rgb, seg, rng=np.random.default_rng(seed), **options)
    for name in ("xyz", "rgb", "instance_id"):
        assert np.array_equal(getattr(ours, name), getattr(theirs, name)), name
