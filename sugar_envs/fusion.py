"""Fusing camera points into the fixed-size observation cloud (pure numpy, no simulator).

Order of operations (docs/environment.md): drop pixels without geometry, crop to the workspace box, remove the
table (points at or below the table top plus a margin) unless it is kept, drop the entities asked for (robot links
the options leave out), keep one point per voxel, then sample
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
    keep = np.ones(len(xyz), dtype=bool)
    for axis in range(3):  # one column at a time: ~3x faster than comparing (M, 3) rows and reducing them
        column = xyz[:, axis]
        keep &= column >= low[axis]
        keep &= column <= high[axis]
    return keep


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
    # keys column by column: min and max of a contiguous column are ~5x faster than reductions over (M, 3) rows
    keys = [np.floor(xyz[:, axis] / voxel_size).astype(np.int64) for axis in range(3)]
    lows = [column.min() for column in keys]
    extent = [int(column.max()) - int(low) + 1 for column, low in zip(keys, lows, strict=True)]
    if float(extent[0]) * extent[1] * extent[2] >= 2.0**62:  # too many voxels to number in one int64
        return voxel_first_indices_by_rows(xyz, voxel_size)
    packed = ((keys[0] - lows[0]) * extent[1] + (keys[1] - lows[1])) * extent[2] + (keys[2] - lows[2])
    # one int64 per voxel; a stable sort puts each voxel's first point at the head of its run, and marking the
    # heads in a mask gives them in index order without np.unique's second sort
    order = np.argsort(packed, kind="stable")
    ordered = packed[order]
    head = np.ones(len(ordered), dtype=bool)
    np.not_equal(ordered[1:], ordered[:-1], out=head[1:])
    first = np.zeros(len(xyz), dtype=bool)
    first[order[head]] = True
    return np.flatnonzero(first)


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
    drop_ids: np.ndarray | tuple = (),
) -> FusedCloud:
    """Fuse raw camera points (M, 3) world xyz, (M, 3) uint8 rgb, (M,) segmentation (0 = no geometry);
    points whose segmentation id is in ``drop_ids`` are left out."""
    if not (len(xyz) == len(rgb) == len(segmentation)):
        raise ValueError(f"mismatched inputs: {len(xyz)} xyz, {len(rgb)} rgb, {len(segmentation)} ids")
    keep = crop_mask(xyz, np.asarray(workspace_low), np.asarray(workspace_high))
    keep &= segmentation != 0
    if not keep_table:
        keep &= xyz[:, 2] > TABLE_TOP_Z + table_margin
    if len(drop_ids):
        keep &= ~np.isin(segmentation, np.asarray(drop_ids))
    # compose the three selections as indices and gather each array once, at the end
    chosen = np.flatnonzero(keep)
    chosen = chosen[voxel_first_indices(xyz[chosen], voxel_size)]
    chosen = chosen[sample_fixed(len(chosen), num_points, rng)]
    return FusedCloud(
        xyz=xyz[chosen].astype(np.float32),
        rgb=(rgb[chosen].astype(np.float32) / 255.0),
        instance_id=segmentation[chosen].astype(np.int32),
    )
