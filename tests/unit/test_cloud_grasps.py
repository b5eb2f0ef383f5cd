"""Grasps refined on an observed cloud: normals, the collision-free and centred result, the fallbacks, the
top-down control."""

import numpy as np
import pytest
import trimesh

from sugar_envs.scenes.cloud_grasps import (
    CloudRefineConfig,
    cloud_normals,
    refine_grasps,
    refine_on_cloud,
    topdown_centroid_grasps,
)
from sugar_envs.scenes.grasps import FINGER_Z, PANDA_MAX_OPENING, _points_in_hand, hand_boxes


def box_surface(extents, count=4000, seed=0) -> np.ndarray:
    """Points spread over the surface of an axis-aligned box centred at the origin."""
    rng = np.random.default_rng(seed)
    half = np.asarray(extents) / 2
    points = rng.uniform(-half, half, size=(count, 3))
    axis = rng.integers(0, 3, size=count)
    points[np.arange(count), axis] = half[axis] * rng.choice([-1.0, 1.0], size=count)
    return points


def test_normals_of_a_plane_and_a_sphere():
    rng = np.random.default_rng(1)
    plane = np.column_stack([rng.uniform(-0.05, 0.05, (500, 2)), np.zeros(500)])
    assert np.allclose(np.abs(cloud_normals(plane)[:, 2]), 1, atol=1e-6)
    sphere = rng.normal(size=(2000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    cosine = np.abs((cloud_normals(sphere * 0.03) * sphere).sum(axis=1))
    assert np.median(cosine) > 0.99


def test_topdown_grasps_are_rotations_pointing_down_over_the_centroid():
    cloud = box_surface((0.04, 0.03, 0.06)) + (0.1, -0.2, 0.03)
    poses = topdown_centroid_grasps(cloud, np.array([0.0, 0.7, 2.0]), depth=0.02)
    for pose in poses:
        rotation = pose[:3, :3]
        assert np.allclose(rotation.T @ rotation, np.eye(3)) and np.linalg.det(rotation) == pytest.approx(1)
        assert np.allclose(rotation[:, 2], (0, 0, -1))
        assert np.allclose(pose[:3, 3], (*cloud.mean(axis=0)[:2], cloud[:, 2].max() - 0.02))
    assert np.allclose(poses[1, :3, 1], (np.cos(0.7), np.sin(0.7), 0))


def test_a_refined_grasp_touches_no_point_and_closes_through_the_centre():
    cloud = box_surface((0.04, 0.03, 0.06))
    normals = cloud_normals(cloud)
    rng = np.random.default_rng(2)
    yaws = rng.uniform(0, np.pi, size=6)
    for yaw, start in zip(yaws, topdown_centroid_grasps(cloud, yaws), strict=True):
        start[:3, 3] += start[:3, :3] @ (0.008, 0.01, 0.0)  # off the centre, across the pads and along closing
        pose, score = refine_on_cloud(start, cloud, normals)
        assert pose is not None and np.isfinite(score), yaw
        assert np.allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3))
        # the hand model of the grasp sampler, opened fully as the lift test opens it, holds no point of the cloud
        assert not _points_in_hand(cloud, pose[None], np.array([PANDA_MAX_OPENING]), 0.0)[0]
        axis, tcp = pose[:3, 1], pose[:3, 3]
        off_line = tcp - (tcp @ axis) * axis  # the centroid is the origin
        assert np.linalg.norm(off_line) < 0.006
        # closes on two opposite faces (the search turns in 15-degree steps; a random yaw is up to 45 degrees off)
        assert max(abs(axis[0]), abs(axis[1])) > np.cos(np.radians(20))


def test_nothing_refines_on_an_object_wider_than_the_hand():
    cloud = box_surface((0.12, 0.12, 0.12))
    start = topdown_centroid_grasps(cloud, np.array([0.3, 1.2]))
    pose, score = refine_on_cloud(start[0], cloud, cloud_normals(cloud))
    assert pose is None and score == -np.inf
    assert np.array_equal(refine_grasps(start, cloud, 2), start)


def test_only_points_level_with_the_pads_are_held():
    plate = box_surface((0.03, 0.03, 0.004))
    start = topdown_centroid_grasps(plate, np.array([0.4]), depth=0.022)[0]  # the plate 2 cm behind the TCP
    only_here = CloudRefineConfig(depth_offsets=(0.0,))
    assert refine_on_cloud(start, plate, cloud_normals(plate), only_here)[0] is None  # behind the pads
    whole_fingers = CloudRefineConfig(depth_offsets=(0.0,), contact_z=FINGER_Z)
    assert refine_on_cloud(start, plate, cloud_normals(plate), whole_fingers)[0] is not None


def test_refined_grasps_come_first_best_score_first_then_the_rest_in_order():
    cloud = box_surface((0.04, 0.03, 0.06))
    good = topdown_centroid_grasps(cloud, np.array([0.2, 1.4]))
    away = good[0].copy()
    away[:3, 3] += (0.5, 0.0, 0.0)  # nothing between its pads
    poses = np.stack([away, good[0], good[1]])
    normals = cloud_normals(cloud)
    scores = [refine_on_cloud(p, cloud, normals)[1] for p in good]
    chosen = refine_grasps(poses, cloud, 3)
    first = int(np.argmax(scores))
    assert np.allclose(chosen[0], refine_on_cloud(good[first], cloud, normals)[0])
    assert np.allclose(chosen[1], refine_on_cloud(good[1 - first], cloud, normals)[0])
    assert np.array_equal(chosen[2], away)
    assert len(refine_grasps(poses, cloud, 1)) == 1


def test_a_floor_keeps_the_hand_above_it():
    """A flat box lying on a floor at z = 0 (the cloud without the floor, as a single-object sample is): a top-down
    grasp 2 cm below its top puts the fingertips into the floor; with ``floor_z`` the refinement moves them out,
    checked on the corners of ``hand_boxes``; a floor above the object leaves nothing."""
    cloud = box_surface((0.05, 0.03, 0.02)) + (0.0, 0.0, 0.01)
    normals = cloud_normals(cloud)
    start = topdown_centroid_grasps(cloud, np.array([0.3]), depth=0.02)[0]

    def lowest(pose):
        return min(trimesh.creation.box(extents=extents, transform=pose @ placed).vertices[:, 2].min()
                   for extents, placed in hand_boxes(PANDA_MAX_OPENING, 0.0))

    assert lowest(start) < 0
    config = CloudRefineConfig(floor_z=0.0)
    pose, _ = refine_on_cloud(start, cloud, normals, config)
    assert pose is not None and lowest(pose) > config.margin
    assert not _points_in_hand(cloud, pose[None], np.array([PANDA_MAX_OPENING]), 0.0)[0]
    free, _ = refine_on_cloud(start, cloud, normals)
    assert free is not None and lowest(free) < config.margin  # without the floor the best pose is too close
    assert refine_on_cloud(start, cloud, normals, CloudRefineConfig(floor_z=0.05))[0] is None
    assert np.allclose(refine_grasps(start[None], cloud, 1, config, normals)[0], pose)


def test_bad_input_is_refused():
    cloud = box_surface((0.04, 0.03, 0.06))
    with pytest.raises(ValueError, match="count"):
        refine_grasps(topdown_centroid_grasps(cloud, np.zeros(2)), cloud, 3)
    with pytest.raises(ValueError, match="margin"):
        CloudRefineConfig(margin=-0.001)
    with pytest.raises(ValueError, match="contact_z"):
        CloudRefineConfig(contact_z=(0.0, 0.05))
    with pytest.raises(ValueError, match="yaw_degrees"):
        CloudRefineConfig(yaw_degrees=())
    with pytest.raises(ValueError, match="xyz"):
        cloud_normals(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="floor_z"):
        CloudRefineConfig(floor_z=float("nan"))
    with pytest.raises(ValueError, match="normals"):
        refine_grasps(topdown_centroid_grasps(cloud, np.zeros(2)), cloud, 1, normals=np.zeros((3, 3)))
