"""The behaviour-cloning dataset: one sample per (episode, keystep t) of the demo files (no simulator import).

A sample pairs the observation at keystep t with the next keystep:

================  ==========  =========================================================================
key               shape       meaning
================  ==========  =========================================================================
``points``        (P, 6)      cloud at t, SUGAR-normalised: (xyz - c) / r, rgb * 2 - 1; P = ``num_points``
                              points re-sampled at random (without replacement when there are enough)
``centre``        (3,)        c = mean of the recorded points (world, m)
``radius``        ()          r = max distance of a recorded point to c (m)
``prev_action``   (8,)        gripper state at t: tool position (world, m), quaternion w x y z, open
``target``        (8,)        keystep t + 1 (the action recorded at t), same layout
``step``          ()          t (int64)
``task_index``    ()          index of the task in ``dataset.tasks`` (int64)
``instruction``   str         a random paraphrase when training, the first (evaluation) one otherwise
``task``          str         task id
``centre_idx``    (G,)        with ``grouping=(G, S)``: FPS centres of ``points`` (computed in the loader)
``group_idx``     (G, S)      with ``grouping``: kNN members of each centre
================  ==========  =========================================================================

``PolicyBatch.collate`` batches samples into the model's input.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from transforms3d.quaternions import qmult

from sugar_envs.geometry import rotation_z, yaw_quat
from sugar_envs.options import EnvOptions
from sugar_policy.bc.demo_format import DemoFile, Episode, demo_path
from sugar_policy.model.processor import prepare_cloud


def rotate_sample_about_z(points: np.ndarray, centre: np.ndarray, actions: list[np.ndarray], angle: float):
    """Rotate a normalised cloud (N, 6) and world-frame keystep actions (8,) by ``angle`` about the vertical
    axis through the cloud centre: the whole scene, robot included, turns rigidly."""
    rotation = rotation_z(angle).astype(np.float32)
    points = points.copy()
    points[:, :3] = points[:, :3] @ rotation.T
    turned = []
    for action in actions:
        action = action.astype(np.float32).copy()
        action[:3] = rotation @ (action[:3] - centre) + centre
        action[3:7] = qmult(yaw_quat(angle), action[3:7])
        turned.append(action)
    return points, turned


@dataclass(frozen=True)
class _Item:
    episode: int
    step: int


class KeystepDataset(Dataset):
    """Keystep samples of the given tasks from a demo directory (``<task_id>.h5`` files)."""

    def __init__(self, directory: str | Path, tasks: list[str] | tuple[str, ...], num_points: int = 4096,
                 train: bool = True, seed: int = 0, max_demos: int | None = None,
                 env_options: EnvOptions | None = None,
                 grouping: tuple[int, int] | None = None, yaw_augmentation: float = 0.0,
                 balance_tasks: bool = False):
        """
        Args:
            directory: demo directory written by ``sugar-bc collect``.
            tasks: task ids to load (each needs its file); their order defines ``task_index``.
            num_points: points per sample fed to the model.
            train: sample paraphrases and re-sample points at random (else first paraphrase, fixed sampling).
            seed: base seed of the per-sample random generator.
            max_demos: use only the first ``max_demos`` episodes (by seed) of each task.
            env_options: if given, files recorded with other env options are refused; if not, every file must have
                the first one's. Either way ``self.env_options`` holds them.
            grouping: (num_groups, group_size) to add the model's FPS/kNN grouping to each sample.
            yaw_augmentation: when training, turn each sample's scene by a uniform angle in [-a, a] (rad) about
                the vertical axis through its centre (cloud, gripper state and target together).
            balance_tasks: ``sample_weights`` gives every task the same share of the draws (else None: every
                sample equally often, so tasks with more keysteps fill more of each batch).
        """
        if not tasks:
            raise ValueError("tasks must name at least one task")
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        self.tasks = tuple(tasks)
        if not 0 <= yaw_augmentation <= np.pi:
            raise ValueError(f"yaw_augmentation must be in [0, pi], got {yaw_augmentation}")
        self.num_points, self.train, self.seed, self.grouping = num_points, train, seed, grouping
        self.yaw_augmentation, self.balance_tasks = yaw_augmentation, balance_tasks
        self.epoch = 0
        self.episodes: list[Episode] = []
        self.episode_task: list[int] = []
        for task_index, task_id in enumerate(self.tasks):
            with DemoFile(demo_path(directory, task_id), task_id=task_id, env_options=env_options) as demo:
                env_options = demo.env_options  # the next files must match it
                seeds = demo.seeds[:max_demos] if max_demos is not None else demo.seeds
                if max_demos is not None and len(seeds) < max_demos:
                    raise ValueError(f"{demo.path} has {len(seeds)} demos, {max_demos} asked for")
                for seed_ in seeds:
                    self.episodes.append(demo.episode(seed_))
                    self.episode_task.append(task_index)
        self.env_options: EnvOptions = env_options
        """The env options every file was recorded with."""
        self.items = [_Item(e, t) for e, episode in enumerate(self.episodes) for t in range(episode.num_keysteps)]

    def sample_weights(self) -> torch.Tensor | None:
        """(len,) draw weights that give each task the same total (with ``balance_tasks``), else None."""
        if not self.balance_tasks:
            return None
        task_of = torch.tensor([self.episode_task[item.episode] for item in self.items])
        return 1.0 / torch.bincount(task_of).double()[task_of]

    def set_epoch(self, epoch: int) -> None:
        """Change the random draws (points, paraphrase) for a new pass over the data."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        item = self.items[index]
        episode = self.episodes[item.episode]
        rng = np.random.default_rng([self.seed, self.epoch if self.train else 0, index])
        xyz = episode.xyz[item.step].astype(np.float32)
        rgb = episode.rgb[item.step].astype(np.float32) / 255.0
        prev_action, target = episode.gripper[item.step], episode.actions[item.step]
        if self.train and self.yaw_augmentation > 0:
            # its own stream, so that turning a sample leaves its point re-sampling unchanged
            angle = np.random.default_rng([self.seed, self.epoch, index, 1]).uniform(-self.yaw_augmentation,
                                                                                  self.yaw_augmentation)
            centre = xyz.mean(axis=0)
            rotated, (prev_action, target) = rotate_sample_about_z(
                np.concatenate([xyz - centre, rgb], axis=1), centre, [prev_action, target], angle)
            xyz = rotated[:, :3] + centre
        cloud = prepare_cloud(xyz, rgb, self.num_points, rng, self.grouping)
        instructions = episode.instructions
        instruction = instructions[int(rng.integers(len(instructions)))] if self.train else instructions[0]
        return {
            **cloud,
            "prev_action": torch.from_numpy(np.asarray(prev_action, np.float32)),
            "target": torch.from_numpy(np.asarray(target, np.float32)),
            "step": torch.tensor(item.step, dtype=torch.int64),
            "task_index": torch.tensor(self.episode_task[item.episode], dtype=torch.int64),
            "instruction": instruction,
            "task": self.tasks[self.episode_task[item.episode]],
        }
