import numpy as np
import pytest
import torch
from transforms3d.quaternions import quat2mat

from sugar_policy.bc.dataset import KeystepDataset, rotate_sample_about_z
from sugar_policy.bc.demo_format import consolidate, file_metadata, write_part
from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.processor import normalise_cloud
from tests.unit.test_demo_format import OPTIONS, TASK, make_episode


@pytest.fixture
def demo_dir(tmp_path):
    meta = file_metadata(TASK, OPTIONS, "0.1.0", "abc")
    for seed in (0, 1):
        write_part(tmp_path, TASK, meta, make_episode(seed, steps=3, n=16))
    consolidate(tmp_path, TASK, meta)
    return tmp_path


def test_normalisation_centres_and_scales_into_the_unit_ball():
    xyz = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]], np.float32)
    rgb = np.array([[0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5], [1, 0, 0]], np.float32)
    points, centre, radius = normalise_cloud(xyz, rgb)
    assert np.allclose(centre, [0.5, 0.5, 0.5])
    assert np.isclose(radius, np.linalg.norm([1.5, -0.5, -0.5]))
    assert np.isclose(np.linalg.norm(points[:, :3], axis=1).max(), 1.0)
    assert np.allclose(points[:, 3:], rgb * 2 - 1)
    with pytest.raises(ValueError, match="coincide"):
        normalise_cloud(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.float32))


def test_samples_pair_keystep_t_with_keystep_t_plus_1(demo_dir):
    data = KeystepDataset(demo_dir, [TASK], num_points=32, train=False)
    assert len(data) == 2 * 3
    episode = data.episodes[0]
    sample = data[1]  # episode 0, keystep 1
    assert sample["points"].shape == (32, 6) and sample["points"].dtype == torch.float32
    assert torch.allclose(sample["prev_action"], torch.from_numpy(episode.gripper[1]))
    assert torch.allclose(sample["target"], torch.from_numpy(episode.actions[1]))
    assert sample["step"].item() == 1 and sample["task"] == TASK and sample["task_index"].item() == 0
    assert sample["instruction"] == episode.instructions[0]
    world = sample["points"][:, :3] * sample["radius"] + sample["centre"]
    recorded = {tuple(p) for p in np.round(episode.xyz[1].astype(np.float32), 3)}
    assert all(tuple(p) in recorded for p in np.round(world.numpy(), 3))


def test_eval_sampling_is_fixed_and_train_sampling_changes_with_the_epoch(demo_dir):
    evaluation = KeystepDataset(demo_dir, [TASK], num_points=8, train=False)
    assert torch.equal(evaluation[0]["points"], evaluation[0]["points"])
    train = KeystepDataset(demo_dir, [TASK], num_points=8, train=True, seed=1)
    first = train[0]["points"]
    assert torch.equal(first, train[0]["points"])  # same epoch, same draw
    train.set_epoch(1)
    assert not torch.equal(first, train[0]["points"])
    paraphrases = set()
    for epoch in range(20):
        train.set_epoch(epoch)
        paraphrases.add(train[0]["instruction"])
    assert paraphrases == set(train.episodes[0].instructions)


def test_collate_stacks_tensors_and_lists_strings(demo_dir):
    data = KeystepDataset(demo_dir, [TASK], num_points=8)
    batch = PolicyBatch.collate([data[i] for i in range(4)])
    assert batch.points.shape == (4, 8, 6) and batch.target.shape == (4, 8)
    assert batch.radius.shape == (4,) and len(batch.instruction) == 4 and batch.task == [TASK] * 4


def test_missing_files_and_too_few_demos_raise(demo_dir):
    with pytest.raises(FileNotFoundError):
        KeystepDataset(demo_dir, ["SugarReachTarget-v0"])
    with pytest.raises(ValueError, match="has 2 demos, 5 asked"):
        KeystepDataset(demo_dir, [TASK], max_demos=5)
    assert len(KeystepDataset(demo_dir, [TASK], max_demos=1)) == 3


def test_yaw_rotation_turns_cloud_gripper_and_target_together():
    rng = np.random.default_rng(0)
    centre = np.array([0.1, -0.2, 0.3], np.float32)
    points = np.concatenate([rng.normal(size=(20, 3)), rng.uniform(size=(20, 3))], 1).astype(np.float32)
    action = np.array([0.4, 0.1, 0.5, 0, 1, 0, 0, 1], np.float32)
    turned_points, (turned,) = rotate_sample_about_z(points, centre, [action], np.pi / 2)
    assert np.allclose(turned_points[:, 3:], points[:, 3:])  # colours untouched
    assert np.allclose(turned_points[:, :2], np.stack([-points[:, 1], points[:, 0]], 1), atol=1e-6)
    assert np.allclose(turned[:3] - centre, [-(0.1 + 0.2), 0.4 - 0.1, 0.5 - 0.3], atol=1e-6)
    quarter = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.allclose(quat2mat(turned[3:7]), quarter @ quat2mat(action[3:7]), atol=1e-6)
    assert turned[7] == 1


def test_augmented_training_samples_keep_the_target_on_the_same_point(demo_dir):
    plain = KeystepDataset(demo_dir, [TASK], num_points=16, train=True, seed=3)
    turned = KeystepDataset(demo_dir, [TASK], num_points=16, train=True, seed=3, yaw_augmentation=np.pi)
    a, b = plain[0], turned[0]
    assert torch.equal(a["points"][:, 3:], b["points"][:, 3:])  # same resampling, same colours
    world_a = a["points"][:, :3] * a["radius"] + a["centre"]
    world_b = b["points"][:, :3] * b["radius"] + b["centre"]
    dist_a = (world_a - a["target"][:3]).norm(dim=1)
    dist_b = (world_b - b["target"][:3]).norm(dim=1)
    assert torch.allclose(dist_a, dist_b, atol=1e-4) and not torch.allclose(world_a, world_b)
    with pytest.raises(ValueError, match="yaw_augmentation"):
        KeystepDataset(demo_dir, [TASK], yaw_augmentation=4.0)


def test_every_task_file_must_share_the_first_ones_env_options(demo_dir):
    assert KeystepDataset(demo_dir, [TASK]).env_options == OPTIONS
    other = "SugarReachTarget-v0"
    meta = file_metadata(other, OPTIONS.replace(robot_mesh="full"), "0.1.0", "abc")
    write_part(demo_dir, other, meta, make_episode(0, steps=1, n=16))
    consolidate(demo_dir, other, meta)
    with pytest.raises(ValueError, match="recorded with other env options"):
        KeystepDataset(demo_dir, [TASK, other])
