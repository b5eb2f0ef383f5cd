"""The three cameras of every task, in one place.

RLBench's exact camera poses live in a binary scene file; these are ours. Both shoulder cameras sit above the
robot base, left and right, and look down at the workspace centre so that each sees the whole workspace; the
wrist camera is ManiSkill's Panda hand camera (mounted on ``camera_link``, 90 degree field of view).
"""

from __future__ import annotations

import numpy as np
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils

LEFT_SHOULDER_UID = "left_shoulder"
RIGHT_SHOULDER_UID = "right_shoulder"
WRIST_CAMERA_UID = "wrist"
CAMERA_UIDS = (LEFT_SHOULDER_UID, RIGHT_SHOULDER_UID, WRIST_CAMERA_UID)
"""Fusion order of the cameras' points."""

WORKSPACE_CENTRE = (0.05, 0.0, 0.0)
SHOULDER_EYES = {
    LEFT_SHOULDER_UID: (-0.5, 0.5, 1.0),
    RIGHT_SHOULDER_UID: (-0.5, -0.5, 1.0),
}
SHOULDER_FOV = np.deg2rad(50.0)
NEAR, FAR = 0.01, 4.0


def shoulder_camera_configs(image_size: int, shader_pack: str = "minimal") -> list[CameraConfig]:
    """The two fixed shoulder cameras at ``image_size`` x ``image_size``."""
    return [
        CameraConfig(uid=uid, pose=sapien_utils.look_at(eye, WORKSPACE_CENTRE), width=image_size,
                     height=image_size, fov=SHOULDER_FOV, near=NEAR, far=FAR, shader_pack=shader_pack)
        for uid, eye in SHOULDER_EYES.items()
    ]


def read_pictures(sensor, shader_pack: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A captured camera's colour (H, W, 3) uint8, its points in the camera's OpenGL frame in mm (H, W, 3) int16
    and its segmentation ids (H, W) int32: what ManiSkill's ``get_obs`` gives (its texture transforms of the
    ``minimal`` and ``default`` packs), read from SAPIEN as numpy arrays. ManiSkill's path goes through torch: with
    torch on more than one thread, torch's OpenMP threads spin beside lavapipe while it renders the other
    cameras: 4-8 ms more an observation on TakeMoney's scene."""
    cameras = sensor.camera._render_cameras  # the SAPIEN cameras behind a ManiSkill camera, one per sub-scene
    if len(cameras) != 1:
        raise RuntimeError(f"camera {sensor.uid!r} has {len(cameras)} SAPIEN cameras; the CPU simulation has one")
    camera = cameras[0]
    if shader_pack == "minimal":  # Color: r8g8b8a8 unorm; PositionSegmentation: int16 mm and the id
        position_segmentation = camera.get_picture("PositionSegmentation")
        return (camera.get_picture("Color")[..., :3], position_segmentation[..., :3],
                position_segmentation[..., 3].astype(np.int32))
    if shader_pack == "default":  # float32 colour in [0, 1] and position in m; segmentation's channel 1: actor id
        return ((camera.get_picture("Color")[..., :3] * 255).astype(np.uint8),
                (camera.get_picture("Position")[..., :3] * 1000).astype(np.int16),
                camera.get_picture("Segmentation")[..., 1].astype(np.int32))
    raise ValueError(f"shader_pack must be 'minimal' or 'default', got {shader_pack!r}")
