"""Fusing camera points into the fixed-size observation cloud (pure numpy, no simulator).

Order of operations (docs/environment.md): drop pixels without geometry, crop to the workspace box, remove the
table (points at or below the table top plus a margin) unless it is kept, keep one point per voxel, then sample
exactly N points (without replacement when there are enough, every point once plus random repeats when not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TABLE_TOP_Z = 0.0
"""Height of the table surface in ManiSkill's table scene (world frame, m)."""


@dataclass(frozen=True)
class FusedCloud:
    """The fixed-size observation cloud."""

    xyz: np.ndarray
    """(N, 3) float32, world frame, metres."""
    rgb: np.ndarray
    """(N, 3) float32 in [0, 1]."""
    instance_id: np.ndarray
    """(N,) int32 segmentation id of the entity each point belongs to (ManiSkill's per-scene id)."""


def crop_mask(xyz: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(M,) bool: points inside the closed box [low, high]."""
    return np.all((xyz >= low) & (xyz <= high), axis=1)


def voxel_first_indices_by_rows(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """``voxel_first_indices`` through ``np.unique`` over (M, 3) rows of voxel keys: the earlier implementation,
    kept as the fallback for boxes too large to number and as the reference the tests and benchmark compare to."""
    if voxel_size <= 0:
        return np.arange(len(xyz))
    _, first = np.unique(np.floor(xyz / voxel_size).astype(np.int64), axis=0, return_index=True)
    return np.sort(first)


def voxel_first_indices(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (sorted) of the first point falling in each occupied voxel of edge ``voxel_size``."""
    if voxel_size <= 0 or len(xyz) == 0:
        return np.arange(len(xyz))
    keys = np.floor(xyz / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    extent = keys.max(axis=0) + 1
    if np.prod(extent.astype(np.float64)) >= 2.0**62:  # too many voxels to number in one int64
        return voxel_first_indices_by_rows(xyz, voxel_size)
    # one int64 per voxel: np.unique on a flat array is ~4x faster than on rows and keeps the same first indices
    packed = (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]
    _, first = np.unique(packed, return_index=True)
    return np.sort(first)


def sample_fixed(count: int, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices selecting exactly ``num_points`` of ``count`` points: a random subset, or all plus repeats."""
    if count <= 0:
        raise ValueError("cannot sample a fixed-size cloud from zero points (is the workspace box empty?)")
    if count >= num_points:
        return rng.choice(count, size=num_points, replace=False)
    extra = rng.choice(count, size=num_points - count, replace=True)
    return rng.permutation(np.concatenate([np.arange(count), extra]))


def fuse_points(
    xyz: np.ndarray,
    rgb: np.ndarray,
    segmentation: np.ndarray,
    *,
    workspace_low: np.ndarray,
    workspace_high: np.ndarray,
    num_points: int,
    voxel_size: float,
    keep_table: bool,
    table_margin: float,
    rng: np.random.Generator,
    voxel_indices=voxel_first_indices,
) -> FusedCloud:
    """Fuse raw camera points (M, 3) world xyz, (M, 3) uint8 rgb, (M,) segmentation (0 = no geometry);
    ``voxel_indices(xyz, voxel_size)`` picks the point kept per voxel (a reference can be passed to compare)."""
    if not (len(xyz) == len(rgb) == len(segmentation)):
        raise ValueError(f"mismatched inputs: {len(xyz)} xyz, {len(rgb)} rgb, {len(segmentation)} ids")
    keep = (segmentation != 0) & crop_mask(xyz, np.asarray(workspace_low), np.asarray(workspace_high))
    if not keep_table:
        keep &= xyz[:, 2] > TABLE_TOP_Z + table_margin
    xyz, rgb, segmentation = xyz[keep], rgb[keep], segmentation[keep]
    voxels = voxel_indices(xyz, voxel_size)
    xyz, rgb, segmentation = xyz[voxels], rgb[voxels], segmentation[voxels]
    pick = sample_fixed(len(xyz), num_points, rng)
    return FusedCloud(
        xyz=xyz[pick].astype(np.float32),
        rgb=(rgb[pick].astype(np.float32) / 255.0),
        instance_id=segmentation[pick].astype(np.int32),
    )
