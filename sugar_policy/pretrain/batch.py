"""One corpus sample made ready for the pre-training network: normalised, augmented, the plane kept or not.

As SUGAR prepares its scenes: the table (the plane, instance 0) is kept with probability ``keep_plane`` (else the
cloud is refilled from the objects' points), the cloud is rotated by a random angle about the vertical, then
normalised like the policy's input (xyz (p - c) / r with c the cloud's centre and r its largest distance from it;
rgb * 2 - 1). Grasp poses get the same rotation and normalisation, so a grasp stays where it was on its object.
Pure numpy: no simulator, no torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sugar_envs.fusion import sample_fixed


@dataclass(frozen=True)
class SamplePrepConfig:
    """How a corpus sample becomes a network input."""

    keep_plane: float = 0.5
    """Probability of keeping the table's points (SUGAR keeps the plane half the time)."""
    rotate: bool = True
    """Rotate each cloud by a uniform random angle about the vertical (z)."""

    def __post_init__(self) -> None:
        if isinstance(self.keep_plane, bool) or not isinstance(self.keep_plane, (int, float)) \
                or not 0 <= self.keep_plane <= 1:
            raise ValueError(f"keep_plane must be a probability in [0, 1], got {self.keep_plane!r}")
        if not isinstance(self.rotate, bool):
            raise ValueError(f"rotate must be True or False, got {self.rotate!r}")


@dataclass
class PreparedSample:
    """A sample in the network's frame."""

    points: np.ndarray
    """(N, 6) float32: normalised xyz, rgb in [-1, 1]."""
    instance_id: np.ndarray
    """(N,) int64: 0 the plane (absent when dropped), 1..K the objects."""
    grasp_valid: np.ndarray
    """(N,) bool."""
    grasp_pose: np.ndarray
    """(N, 4, 4) float32 grasp poses in the normalised frame (identity where not valid)."""
    centre: np.ndarray
    """(3,) world centre c of the rotated cloud."""
    radius: float
    """Normalisation radius r (m)."""
    rotation: np.ndarray
    """(3, 3) the rotation applied about z (world frame, before normalising)."""
    plane_kept: bool


def z_rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def prepare_sample(sample: dict, config: SamplePrepConfig, rng: np.random.Generator) -> PreparedSample:
    """``sample`` as ``read_samples`` yields it -> the network's input and targets (same N points)."""
    xyz, rgb = sample["points"][:, :3].astype(np.float64), sample["points"][:, 3:]
    instance_id = sample["instance_id"].astype(np.int64)
    valid, pose = sample["grasps"]["valid"], sample["grasps"]["pose"].astype(np.float64)
    count = len(xyz)
    on_objects = np.flatnonzero(instance_id > 0)
    keep = bool(rng.random() < config.keep_plane) or len(on_objects) == 0 or not (instance_id == 0).any()
    pick = np.arange(count) if keep else on_objects[sample_fixed(len(on_objects), count, rng)]
    xyz, rgb, instance_id, valid, pose = xyz[pick], rgb[pick], instance_id[pick], valid[pick], pose[pick]
    rotation = z_rotation(rng.uniform(0, 2 * np.pi)) if config.rotate else np.eye(3)
    xyz = xyz @ rotation.T
    centre = (xyz.min(axis=0) + xyz.max(axis=0)) / 2
    radius = float(np.linalg.norm(xyz - centre, axis=1).max()) or 1.0
    grasp = np.tile(np.eye(4), (count, 1, 1))
    grasp[valid, :3, :3] = rotation @ pose[valid, :3, :3]
    grasp[valid, :3, 3] = ((pose[valid, :3, 3] @ rotation.T) - centre) / radius
    points = np.concatenate([(xyz - centre) / radius, rgb * 2 - 1], axis=1)
    return PreparedSample(points=points.astype(np.float32), instance_id=instance_id, grasp_valid=valid.copy(),
                          grasp_pose=grasp.astype(np.float32), centre=centre, radius=radius, rotation=rotation,
                          plane_kept=keep)


def grasp_neighbour_index(xyz: np.ndarray, instance_id: np.ndarray, valid: np.ndarray, count: int) -> np.ndarray:
    """(N, count) int64 indices into the N points: for a point with a grasp, itself and then its nearest other
    points with a grasp on the same instance, nearest first (its own index repeated where the instance has fewer
    than ``count``); for a point without one, its own index ``count`` times. Their grasps are the poses the grasp
    loss may match the point's prediction to (``losses.grasp_loss``'s ``neighbours``)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    index = np.repeat(np.arange(len(xyz))[:, None], count, axis=1)
    for instance in np.unique(instance_id[valid]):
        rows = np.flatnonzero(valid & (instance_id == instance))
        k = min(count, len(rows))
        if k < 2:
            continue
        _, nearest = cKDTree(xyz[rows]).query(xyz[rows], k=k)
        nearest = rows[nearest]
        # a point's duplicates (a refilled cloud repeats points) may come first: put the point itself in front
        own = nearest == rows[:, None]
        first = np.where(own.any(axis=1), own.argmax(axis=1), 0)
        nearest[np.arange(len(rows)), first] = nearest[:, 0]
        nearest[:, 0] = rows
        index[rows, :k] = nearest
    return index
