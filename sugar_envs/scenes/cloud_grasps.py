"""Grasps refined on an observed point cloud: a local search around a predicted TCP pose for a hand pose that
touches no point, holds points between its rubber pads with contacts facing the closing axis, and closes near the
cloud's centroid.

It needs no mesh, only the cloud the policy saw, so it is a decoding step a policy can run on a real robot. The
hand is ``grasps``'s three boxes opened fully (``PANDA_MAX_OPENING``: the fingers of ``grasp_check.lift_trial``
start there), each grown by ``margin`` because a cloud samples a surface sparsely. Every candidate is the pose
turned about its approach axis and shifted across the pads and along the approach, then shifted along the closing
axis to centre the points between the pads. Its score, higher is better:

    min(|n_a . y|, |n_b . y|) + contact_weight * min(#a, #b) - centroid_weight * d_centroid
    - yaw_weight * |yaw| - lateral_weight * |dx| - depth_weight * |dz|

where ``a`` / ``b`` are the points within ``contact_band`` of the outermost points between the pads on the -y / +y
side, ``n`` their mean unsigned cosine with the closing axis ``y`` (normals from local plane fits), and
``d_centroid`` the distance from the cloud's centroid to the closing line. Units: metres and radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sugar_envs.scenes.grasps import (
    FINGER_THICKNESS,
    FINGER_WIDTH,
    FINGER_Z,
    PAD_Z,
    PALM_EXTENTS,
    PALM_Z,
    PANDA_MAX_OPENING,
    hand_lowest_z,
)

FLOOR_SLACK = 0.001
"""Metres beyond ``margin`` above the floor that ``_clearing_depth`` aims for (the closing-axis centring can tilt
the hand's lowest corner by a little)."""


@dataclass(frozen=True)
class CloudRefineConfig:
    """The local search of ``refine_on_cloud`` and its score."""

    yaw_degrees: tuple[float, ...] = (0.0, 15.0, -15.0, 30.0, -30.0, 45.0, -45.0, 60.0, -60.0, 90.0)
    """Turns (degrees) about the approach axis tried."""
    lateral_offsets: tuple[float, ...] = (0.0, -0.005, 0.005, -0.01, 0.01)
    """Shifts (m) along the TCP x axis (across the finger pads) tried."""
    depth_offsets: tuple[float, ...] = (0.0, -0.01, 0.01, 0.02)
    """Shifts (m) along the approach axis tried (positive: the object deeper between the fingers)."""
    contact_z: tuple[float, float] = PAD_Z
    """TCP-frame z range (m) in which the points between the fingers count as held and as contacts: by default the
    rubber pads, where the fingers touch."""
    margin: float = 0.003
    """Gap (m) kept between every cloud point and the hand's boxes."""
    contact_band: float = 0.004
    """Depth (m) of each contact: the points between the pads this close to the outermost ones along y."""
    min_points: int = 10
    """Points needed between the pads."""
    neighbours: int = 16
    """Points per local plane fit for the normals."""
    contact_weight: float = 0.002
    """Score per point of the smaller contact."""
    centroid_weight: float = 30.0
    """Score lost per metre between the closing line and the cloud's centroid (a grasp far from it twists)."""
    yaw_weight: float = 0.05
    """Score lost per radian turned away from the given pose."""
    lateral_weight: float = 5.0
    """Score lost per metre shifted across the pads."""
    depth_weight: float = 2.0
    """Score lost per metre shifted along the approach."""
    floor_z: float | None = None
    """Where set, the z (m, the cloud's frame) of a support the hand must stay ``margin`` above, every corner of
    its boxes (the table top where the cloud has had its table removed); None: no support."""

    def __post_init__(self) -> None:
        for name in ("yaw_degrees", "lateral_offsets", "depth_offsets"):
            values = getattr(self, name)
            if not values or not all(np.isfinite(v) for v in values):
                raise ValueError(f"{name} must be a non-empty tuple of finite numbers, got {values!r}")
        if not FINGER_Z[0] <= self.contact_z[0] < self.contact_z[1] <= FINGER_Z[1]:
            raise ValueError(f"contact_z must be an increasing range within the fingers' {FINGER_Z} m, "
                             f"got {self.contact_z}")
        if not 0 <= self.margin < PANDA_MAX_OPENING / 4:
            raise ValueError(f"margin must be in [0, {PANDA_MAX_OPENING / 4}) m, got {self.margin}")
        if not self.contact_band > 0:
            raise ValueError(f"contact_band must be > 0, got {self.contact_band}")
        if self.min_points < 1 or self.neighbours < 3:
            raise ValueError(f"min_points must be >= 1 and neighbours >= 3, got {self.min_points}, {self.neighbours}")
        for name in ("contact_weight", "centroid_weight", "yaw_weight", "lateral_weight", "depth_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.floor_z is not None and not np.isfinite(self.floor_z):
            raise ValueError(f"floor_z must be a finite number or None, got {self.floor_z!r}")


def cloud_normals(xyz: np.ndarray, neighbours: int = 16) -> np.ndarray:
    """(N, 3) unit normals (unsigned) of a cloud (N, 3): the least-variance direction of each point's neighbours."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) < 3:
        raise ValueError(f"xyz must be (N >= 3, 3), got {xyz.shape}")
    _, index = cKDTree(xyz).query(xyz, k=min(neighbours, len(xyz)))
    patches = xyz[index] - xyz[index].mean(axis=1, keepdims=True)
    return np.linalg.svd(patches, full_matrices=False)[2][:, -1]


def _turn(pose: np.ndarray, yaw: float) -> np.ndarray:
    turn = np.eye(4)
    turn[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    return pose @ turn


def _clearing_depth(pose: np.ndarray, lowest: float | None, config: CloudRefineConfig) -> tuple[float, ...]:
    """With a floor, the shift along the approach that lifts ``pose``'s hand (pointing down; its lowest corner at
    z ``lowest``, None without a floor) ``FLOOR_SLACK`` clear of ``margin`` above it, where it reaches lower: a flat
    object's grasp can be shallower than the depth grid."""
    if config.floor_z is None or pose[2, 2] >= 0:
        return ()
    needed = config.floor_z + config.margin + FLOOR_SLACK - lowest
    return (float(needed / pose[2, 2]),) if needed > 0 else ()


def refine_on_cloud(pose: np.ndarray, xyz: np.ndarray, normals: np.ndarray,
                    config: CloudRefineConfig = CloudRefineConfig()) -> tuple[np.ndarray | None, float]:
    """The best-scoring candidate near ``pose`` (4x4 TCP pose, the cloud's frame) and its score; (None, -inf) when
    no candidate holds ``min_points`` points between the pads with no point in the grown hand boxes (and, with
    ``floor_z``, every box above the floor)."""
    xyz, pose = np.asarray(xyz, dtype=np.float64), np.asarray(pose, dtype=np.float64)
    half, m = PANDA_MAX_OPENING / 2, config.margin
    centroid = xyz.mean(axis=0)
    best, best_score = None, -np.inf
    for yaw in np.radians(config.yaw_degrees):
        turned = _turn(pose, yaw)
        base = (xyz - turned[:3, 3]) @ turned[:3, :3]  # the cloud in the turned TCP frame
        # the hand's lowest corner; a shift s in the TCP frame moves it by (R s)_z
        lowest = hand_lowest_z(turned, [PANDA_MAX_OPENING], 0.0)[0] if config.floor_z is not None else None
        for dz in (*config.depth_offsets, *_clearing_depth(turned, lowest, config)):
            for dx in config.lateral_offsets:
                x, y, z = (base - (dx, 0.0, dz)).T
                pads = (np.abs(x) < FINGER_WIDTH / 2) & (z > config.contact_z[0]) & (z < config.contact_z[1])
                between = pads & (np.abs(y) < half + FINGER_THICKNESS)
                if between.sum() < config.min_points:
                    continue
                low, high = y[between].min(), y[between].max()
                if not config.contact_band <= high - low <= PANDA_MAX_OPENING - 2 * m:
                    continue
                centre = (low + high) / 2
                y = y - centre
                grown = (np.abs(x) < FINGER_WIDTH / 2 + m) & (z > FINGER_Z[0]) & (z < FINGER_Z[1] + m)
                fingers = grown & (np.abs(y) > half - m) & (np.abs(y) < half + FINGER_THICKNESS + m)
                palm = ((np.abs(x) < PALM_EXTENTS[0] / 2 + m) & (np.abs(y) < PALM_EXTENTS[1] / 2 + m)
                        & (z > PALM_Z[0]) & (z < PALM_Z[1] + m))
                if fingers.any() or palm.any():
                    continue
                shift = turned[:3, :3] @ np.array([dx, centre, dz])
                if lowest is not None and lowest + shift[2] <= config.floor_z + m:
                    continue
                candidate = turned.copy()
                candidate[:3, 3] = turned[:3, 3] + shift
                axis = candidate[:3, 1]
                side_a = between & (y < low - centre + config.contact_band)
                side_b = between & (y > high - centre - config.contact_band)
                facing = min(np.abs(normals[side_a] @ axis).mean(), np.abs(normals[side_b] @ axis).mean())
                offset = centroid - candidate[:3, 3]
                offset -= (offset @ axis) * axis
                score = (facing + config.contact_weight * min(side_a.sum(), side_b.sum())
                         - config.centroid_weight * np.linalg.norm(offset) - config.yaw_weight * abs(yaw)
                         - config.lateral_weight * abs(dx) - config.depth_weight * abs(dz))
                if score > best_score:
                    best, best_score = candidate, float(score)
    return best, best_score


def refine_grasps(poses: np.ndarray, xyz: np.ndarray, count: int, config: CloudRefineConfig = CloudRefineConfig(),
                  normals: np.ndarray | None = None) -> np.ndarray:
    """(count, 4, 4): the refinements of ``poses`` (P, 4, 4, best first, e.g. by the model's logit), highest score
    first; where fewer than ``count`` refine, the unrefined poses follow in their order. ``normals``: the cloud's
    ``cloud_normals`` with ``config.neighbours`` where already computed."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not 1 <= count <= len(poses):
        raise ValueError(f"poses must be (P, 4, 4) with 1 <= count <= P, got {poses.shape} and count {count}")
    if normals is None:
        normals = cloud_normals(xyz, config.neighbours)
    elif np.shape(normals) != np.shape(xyz):
        raise ValueError(f"normals must be shaped as xyz {np.shape(xyz)}, got {np.shape(normals)}")
    results = [refine_on_cloud(pose, xyz, normals, config) for pose in poses]
    refined = sorted((k for k, (pose, _) in enumerate(results) if pose is not None), key=lambda k: -results[k][1])
    chosen = [results[k][0] for k in refined] + [poses[k] for k in range(len(poses)) if results[k][0] is None]
    return np.stack(chosen[:count])


def topdown_centroid_grasps(xyz: np.ndarray, yaws: np.ndarray, depth: float = 0.02) -> np.ndarray:
    """(len(yaws), 4, 4) model-free grasps, a control for learned ones: straight down (approach -z) above the
    cloud's centroid, the TCP ``depth`` m below its highest point, the closing axis at each yaw (radians)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    poses = np.tile(np.eye(4), (len(yaws), 1, 1))
    closing = np.stack([np.cos(yaws), np.sin(yaws), np.zeros_like(yaws)], axis=1)
    approach = np.array([0.0, 0.0, -1.0])
    poses[:, :3, 0] = np.cross(closing, approach)
    poses[:, :3, 1] = closing
    poses[:, :3, 2] = approach
    centroid = xyz.mean(axis=0)
    poses[:, :3, 3] = (centroid[0], centroid[1], xyz[:, 2].max() - depth)
    return poses
