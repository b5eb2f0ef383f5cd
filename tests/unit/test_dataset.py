import numpy as np
import pytest
import torch

from sugar_policy.bc.dataset import KeystepDataset, collate_keysteps, normalise_cloud
from sugar_policy.bc.demo_format import consolidate, file_metadata, write_part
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
    batch = collate_keysteps([data[i] for i in range(4)])
    assert batch["points"].shape == (4, 8, 6) and batch["target"].shape == (4, 8)
    assert batch["radius"].shape == (4,) and len(batch["instruction"]) == 4


def test_missing_files_and_too_few_demos_raise(demo_dir):
    with pytest.raises(FileNotFoundError):
        KeystepDataset(demo_dir, ["SugarReachTarget-v0"])
    with pytest.raises(ValueError, match="has 2 demos, 5 asked"):
        KeystepDataset(demo_dir, [TASK], max_demos=5)
    assert len(KeystepDataset(demo_dir, [TASK], max_demos=1)) == 3
