"""The observation cloud is bit-identical to the previous release's fusion of the same camera points, the camera
points to those read through ManiSkill's ``get_obs`` as the previous release did, and the cloud to the
observation of an env that draws the floor (one made for pictures), on every task."""

import numpy as np
import pytest

pytest.importorskip("sapien")

import sugar_envs  # noqa: E402
from benchmarks.env_throughput import previous_camera_points, previous_fusion  # noqa: E402
from sugar_envs.fusion import voxel_first_indices, voxel_first_indices_by_rows  # noqa: E402
from sugar_envs.options import EnvOptions  # noqa: E402
from sugar_envs.rollout import run_expert  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("task_id", sugar_envs.task_ids())
def test_fused_clouds_equal_those_of_the_previous_release(task_id):
    env = EnvOptions().make(task_id)
    obs, _ = env.reset(seed=0)
    raw = env.unwrapped.camera_points()
    assert raw[0].shape[0] == 3 * 128 * 128 and raw[1].dtype == np.uint8
    for ours, theirs in zip(raw, previous_camera_points(env.unwrapped), strict=True):
        assert ours.dtype == theirs.dtype and np.array_equal(ours, theirs)
    fast, reference = env.unwrapped.fuse(*raw), env.unwrapped.fuse(*raw, fusion=previous_fusion)
    env.close()
    for name in ("xyz", "rgb", "instance_id"):
        assert np.array_equal(getattr(fast, name), getattr(reference, name)), name
    xyz, seg = raw[0][raw[2] != 0], raw[2][raw[2] != 0]
    assert np.array_equal(voxel_first_indices(xyz, 0.005), voxel_first_indices_by_rows(xyz, 0.005))
    assert len(np.unique(seg)) > 3
    assert np.array_equal(np.concatenate([fast.xyz, fast.rgb], axis=1), obs["pointcloud"])  # the same render


def test_the_default_shader_packs_pictures_are_read_as_maniskill_reads_them():
    from sugar_envs.observation import ObservationConfig

    env = EnvOptions(observation=ObservationConfig(shader_pack="default")).make("SugarPickLift-v0",
                                                                               render_mode="rgb_array")
    env.reset(seed=0)
    raw = env.unwrapped.camera_points()
    reference = previous_camera_points(env.unwrapped)
    pictures = env.render()
    env.close()
    for ours, theirs in zip(raw, reference, strict=True):
        assert ours.dtype == theirs.dtype and np.array_equal(ours, theirs)
    assert len(np.unique(raw[2])) > 3 and raw[1].max() > 100
    assert np.array_equal(pictures, np.concatenate(np.split(reference[1].reshape(-1, 128, 3), 3), axis=1))


@pytest.mark.parametrize("task_id", sugar_envs.task_ids())
def test_an_episode_is_the_same_whether_the_floor_is_drawn_or_not(task_id):
    """The floor lies below the crop box, so leaving it out of the render changes no observation; an env made for
    pictures draws it, and the pictures show it."""
    rollouts, floor_pixels = [], []
    for render_mode in (None, "rgb_array"):
        env = EnvOptions().make(task_id, render_mode=render_mode)
        rollouts.append(run_expert(env, seed=3))
        _, _, seg = env.unwrapped.camera_points()
        ground = env.unwrapped.task.table_scene.ground.per_scene_id[0].item()
        floor_pixels.append(int(np.count_nonzero(seg == ground)))
        env.close()
    plain, pictured = rollouts
    assert floor_pixels[0] == 0 and floor_pixels[1] > 1000, floor_pixels
    assert len(plain.observations) == len(pictured.observations) > 1
    for a, b in zip(plain.observations, pictured.observations, strict=True):
        for key in ("pointcloud", "instance_id", "gripper_pose", "gripper_open", "keystep"):
            assert np.array_equal(a[key], b[key]), key
    assert plain.info["success"] == pictured.info["success"]


def test_the_placeholder_brdf_table_changes_no_picture(monkeypatch):
    """The cameras bind a 1 x 1 placeholder for SAPIEN's BRDF table (whose computation is most of a process's
    start-up on lavapipe); the minimal shader never samples it, so the pictures equal those with SAPIEN's table."""
    from sugar_envs import base_task
    from sugar_envs.cameras import CAMERA_UIDS

    def pictures(env) -> list[np.ndarray]:
        env.reset(seed=4)
        task = env.unwrapped.task
        task.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        cameras = [task.scene.sensors[uid].camera._render_cameras[0] for uid in CAMERA_UIDS]
        for camera in cameras:
            camera.take_picture()
        return [camera.get_picture(name) for camera in cameras for name in ("Color", "PositionSegmentation")]

    bound = []
    original = base_task.skip_brdf_lut
    monkeypatch.setattr(base_task, "skip_brdf_lut", lambda camera: bound.append(camera) or original(camera))
    with_placeholder = pictures(EnvOptions().make("SugarStackWine-v0"))
    assert len(bound) == len(CAMERA_UIDS)
    monkeypatch.setattr(base_task, "skip_brdf_lut", lambda camera: None)
    with_sapiens_table = pictures(EnvOptions().make("SugarStackWine-v0"))  # computes the table: seconds
    assert len(with_placeholder) == len(with_sapiens_table) == 2 * len(CAMERA_UIDS)
    for ours, theirs in zip(with_placeholder, with_sapiens_table, strict=True):
        assert ours.shape == theirs.shape and np.array_equal(ours, theirs)
    assert len(np.unique(with_placeholder[0][..., :3].reshape(-1, 3), axis=0)) > 20  # a real picture
