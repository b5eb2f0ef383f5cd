"""The processor: a keystep env's observation (or a recorded one) in the form the model reads.

Training (the datasets) and acting (``SugarPolicy.select_action``) share these functions, so a policy sees at
run time exactly what it was trained on: SUGAR's normalisation ((xyz - c) / r with c the mean and r the largest
distance to it, rgb * 2 - 1), a random re-sampling to the model's point count, and the FPS + kNN grouping.
"""

from __future__ import annotations

import numpy as np
import torch

from sugar_policy.model.config import ModelConfig
from sugar_policy.model.grouping import group_cloud


def normalise_cloud(xyz: np.ndarray, rgb01: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """SUGAR's normalisation of a (N, 3) cloud with rgb in [0, 1] -> ((N, 6) points, centre, radius)."""
    centre = xyz.mean(axis=0)
    radius = float(np.linalg.norm(xyz - centre, axis=1).max())
    if radius <= 0:
        raise ValueError("cannot normalise a cloud whose points all coincide")
    points = np.concatenate([(xyz - centre) / radius, rgb01 * 2 - 1], axis=1).astype(np.float32)
    return points, centre.astype(np.float32), radius


def resample_indices(count: int, num_points: int, rng: np.random.Generator) -> np.ndarray:
    return rng.choice(count, size=num_points, replace=count < num_points)


def prepare_cloud(xyz: np.ndarray, rgb01: np.ndarray, num_points: int, rng: np.random.Generator,
                  grouping: tuple[int, int] | None = None) -> dict:
    """Model input from an env cloud: normalised, re-sampled to ``num_points``, grouped when ``grouping`` =
    (groups, group size) is given. Returns tensors ``points``, ``centre``, ``radius`` (+ ``centre_idx``,
    ``group_idx``)."""
    points, centre, radius = normalise_cloud(xyz, rgb01)
    points = points[resample_indices(len(points), num_points, rng)]
    sample = {"points": torch.from_numpy(points), "centre": torch.from_numpy(centre),
              "radius": torch.tensor(radius, dtype=torch.float32)}
    if grouping is not None:
        centres, members = group_cloud(points[:, :3], *grouping)
        sample["centre_idx"], sample["group_idx"] = torch.from_numpy(centres), torch.from_numpy(members)
    return sample


def gripper_state(obs: dict) -> np.ndarray:
    """(8,) float32 tool pose and openness of an env observation."""
    return np.concatenate([obs["gripper_pose"], obs["gripper_open"]]).astype(np.float32)


def observation_sample(obs: dict, config: ModelConfig, rng: np.random.Generator) -> dict:
    """One sample dict (see ``PolicyBatch.collate``) from a keystep env's observation dict as it comes."""
    missing = [k for k in ("pointcloud", "gripper_pose", "gripper_open", "keystep", "instruction") if k not in obs]
    if missing:
        raise ValueError(f"observation lacks {missing}: pass the keystep env's observation dict as it comes")
    cloud = np.asarray(obs["pointcloud"])
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise ValueError(f"pointcloud must be (N, 6) xyz + rgb in [0, 1], got {cloud.shape}")
    sample = prepare_cloud(cloud[:, :3], cloud[:, 3:], config.num_points, rng, (config.num_groups, config.group_size))
    step = min(int(np.asarray(obs["keystep"]).reshape(-1)[0]), config.max_steps - 1)
    return {**sample, "prev_action": torch.from_numpy(gripper_state(obs)),
            "step": torch.tensor(step, dtype=torch.int64), "instruction": str(obs["instruction"])}
