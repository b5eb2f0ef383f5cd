"""A corpus sample made ready for the network: normalised, rotated about z with its grasps, the plane dropped."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sugar_policy.pretrain.batch import SamplePrepConfig, grasp_neighbour_index, prepare_sample


def sample_with_grasps(rng, points=200):
    xyz = np.concatenate([rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.0], (100, 3)),  # the table
                          rng.normal([0.1, 0.0, 0.05], 0.02, (points - 100, 3))])
    instance_id = np.r_[np.zeros(100), np.ones(points - 100)].astype(np.int32)
    valid = instance_id == 1
    pose = np.tile(np.eye(4, dtype=np.float32), (points, 1, 1))
    pose[valid, :3, :3] = Rotation.random(valid.sum(), random_state=1).as_matrix()
    pose[valid, :3, 3] = xyz[valid] + 0.01
    rgb = rng.uniform(0, 1, (points, 3))
    return {"points": np.concatenate([xyz, rgb], axis=1).astype(np.float32), "instance_id": instance_id,
            "grasps": {"valid": valid, "pose": pose, "width": np.where(valid, 0.04, 0).astype(np.float32)}}


def test_normalised_rotated_and_grasps_moved_with_their_points():
    rng = np.random.default_rng(0)
    sample = sample_with_grasps(rng)
    out = prepare_sample(sample, SamplePrepConfig(keep_plane=1.0), np.random.default_rng(5))
    assert out.plane_kept and out.points.shape == (200, 6) and out.points.dtype == np.float32
    assert np.linalg.norm(out.points[:, :3], axis=1).max() == pytest.approx(1.0, abs=1e-5)
    assert out.points[:, 3:].min() >= -1 and out.points[:, 3:].max() <= 1
    # the rotation is about z, and world points come back from the normalised ones
    assert np.allclose(out.rotation[2], [0, 0, 1]) and np.allclose(out.rotation @ out.rotation.T, np.eye(3))
    world = (out.points[:, :3] * out.radius + out.centre) @ out.rotation
    np.testing.assert_allclose(world, sample["points"][:, :3], atol=1e-5)
    # every grasp keeps its offset to its point (scaled by 1 / r) and stays a rotation
    valid = out.grasp_valid
    offset = out.grasp_pose[valid, :3, 3] - out.points[valid, :3]
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), np.sqrt(3) * 0.01 / out.radius, rtol=1e-4)
    np.testing.assert_allclose(np.linalg.det(out.grasp_pose[valid, :3, :3]), 1, atol=1e-5)
    np.testing.assert_allclose(out.grasp_pose[~valid], np.tile(np.eye(4), ((~valid).sum(), 1, 1)))


def test_the_plane_is_dropped_and_the_cloud_refilled_from_the_objects():
    sample = sample_with_grasps(np.random.default_rng(1))
    out = prepare_sample(sample, SamplePrepConfig(keep_plane=0.0, rotate=False), np.random.default_rng(0))
    assert not out.plane_kept and len(out.points) == 200 and (out.instance_id == 1).all() and out.grasp_valid.all()
    kept = [prepare_sample(sample, SamplePrepConfig(), np.random.default_rng(s)).plane_kept for s in range(200)]
    assert 0.35 < np.mean(kept) < 0.65


def test_same_rng_same_sample_and_bad_config_refused():
    sample = sample_with_grasps(np.random.default_rng(2))
    a = prepare_sample(sample, SamplePrepConfig(), np.random.default_rng(3))
    b = prepare_sample(sample, SamplePrepConfig(), np.random.default_rng(3))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.grasp_pose, b.grasp_pose)
    for bad in (dict(keep_plane=1.5), dict(keep_plane=True), dict(rotate=1)):
        with pytest.raises(ValueError):
            SamplePrepConfig(**bad)


def test_grasp_neighbours_are_a_points_nearest_labelled_points_of_its_own_instance():
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-1, 1, (60, 3))
    instance_id = np.repeat([0, 1, 2, 3], 15)
    valid = rng.random(60) < 0.7
    valid[instance_id == 0] = False
    valid[np.flatnonzero(instance_id == 3)[1:]] = False  # instance 3: a single labelled point
    index = grasp_neighbour_index(xyz, instance_id, valid, 4)
    assert index.shape == (60, 4) and index.dtype == np.int64
    for n in range(60):
        peers = np.flatnonzero(valid & (instance_id == instance_id[n]))
        if not valid[n] or len(peers) == 1:
            assert (index[n] == n).all()
            continue
        expected = peers[np.argsort(np.linalg.norm(xyz[peers] - xyz[n], axis=1))][:4]
        assert index[n, 0] == n and list(index[n, :len(expected)]) == list(expected)
        assert (index[n, len(expected):] == n).all()
    # a refilled cloud repeats points: the point itself still comes first, its twin after it
    twins = np.concatenate([xyz[:20], xyz[:20]])
    doubled = grasp_neighbour_index(twins, np.ones(40, int), np.ones(40, bool), 3)
    assert (doubled[:, 0] == np.arange(40)).all() and (doubled[:20, 1] == np.arange(20, 40)).all()
    with pytest.raises(ValueError, match="count"):
        grasp_neighbour_index(xyz, instance_id, valid, 0)
