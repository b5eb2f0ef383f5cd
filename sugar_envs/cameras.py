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
