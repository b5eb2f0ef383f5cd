"""Farthest point sampling and kNN grouping (numpy for the data loader, torch for inference).

Grouping depends only on the input points, so training computes it per sample in the data loader
(``group_cloud``); ``group_cloud_torch`` does the same on a batch on the model's device.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

try:  # optional C++ FPS (extra "fast"): the same indices, ~6x faster than the numpy loop
    import fpsample
except ImportError:
    fpsample = None


def farthest_point_sample(xyz: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """(count,) indices of a farthest-point sampling of (N, 3) ``xyz`` starting at index ``start``."""
    n = len(xyz)
    if not 1 <= count <= n:
        raise ValueError(f"cannot sample {count} of {n} points")
    if fpsample is not None:
        return np.asarray(fpsample.fps_sampling(np.ascontiguousarray(xyz, dtype=np.float32), count,
                                                start_idx=start), dtype=np.int64)
    return farthest_point_sample_numpy(xyz, count, start)


def farthest_point_sample_numpy(xyz: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Pure-numpy ``farthest_point_sample``."""
    n = len(xyz)
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start
    nearest = np.full(n, np.inf)
    for i in range(1, count):
        nearest = np.minimum(nearest, ((xyz - xyz[chosen[i - 1]]) ** 2).sum(axis=1))
        chosen[i] = int(np.argmax(nearest))
    return chosen


def knn_indices(xyz: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) indices of the k nearest points of (N, 3) ``xyz`` to each of (Q, 3) ``queries``, nearest first."""
    _, index = cKDTree(xyz).query(queries, k=k)
    return np.asarray(index, dtype=np.int64).reshape(len(queries), k)


def group_cloud(xyz: np.ndarray, num_groups: int, group_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(G,) centre indices and (G, S) member indices of one (N, 3) cloud."""
    centres = farthest_point_sample(xyz, num_groups)
    return centres, knn_indices(xyz, xyz[centres], group_size)


def farthest_point_sample_torch(xyz: torch.Tensor, count: int) -> torch.Tensor:
    """(B, count) FPS indices of (B, N, 3) ``xyz``, each starting at index 0."""
    batch, n, _ = xyz.shape
    chosen = torch.zeros(batch, count, dtype=torch.long, device=xyz.device)
    nearest = torch.full((batch, n), float("inf"), device=xyz.device)
    rows = torch.arange(batch, device=xyz.device)
    for i in range(1, count):
        last = xyz[rows, chosen[:, i - 1]]  # B 3
        nearest = torch.minimum(nearest, ((xyz - last[:, None]) ** 2).sum(-1))
        chosen[:, i] = nearest.argmax(dim=1)
    return chosen


def group_cloud_torch(xyz: torch.Tensor, num_groups: int, group_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched ``group_cloud``: (B, N, 3) -> (B, G) centre indices, (B, G, S) member indices."""
    centres = farthest_point_sample_torch(xyz, num_groups)
    centre_xyz = torch.gather(xyz, 1, centres[..., None].expand(-1, -1, 3))
    members = torch.cdist(centre_xyz, xyz).topk(group_size, dim=-1, largest=False).indices
    return centres, members
