"""The Panda used by every task: ManiSkill's wrist-camera Panda with a decimated visual mesh by default.

Rendering on a CPU is dominated by the robot's 135k-triangle visual mesh. ``lowpoly_panda_urdf`` writes, once per
cache directory, a copy of ManiSkill's URDF whose visual meshes are quadric-decimated (per coloured part, so the
white/black/accent colours survive); collision meshes stay the shipped ones, so physics and planning are unchanged.
"""

from __future__ import annotations

import re
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import sapien
from mani_skill import PACKAGE_ASSET_DIR, format_path
from mani_skill.agents.controllers import deepcopy_dict
from mani_skill.agents.registration import register_agent
from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils

from sugar_envs.cache import cache_dir
from sugar_envs.cameras import WRIST_CAMERA_UID
from sugar_envs.geometry import ROBOT_BASE_POSITION

PANDA_DIR = Path(PACKAGE_ASSET_DIR) / "robots" / "panda"
FULL_URDF = PANDA_DIR / "panda_v3.urdf"
LOWPOLY_FACE_FRACTION = 0.03
"""Fraction of each visual part's triangles kept (560k -> ~5k triangles for the arm and wrist camera)."""
LOWPOLY_MIN_FACES = 24
"""Parts smaller than this are kept as they are (small coloured markers, screws)."""
LOWPOLY_MAX_FACES = 800
"""No part keeps more (the wrist camera's D415 model alone has 425k triangles)."""
GRIPPER_LINKS = ("panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger")
"""The links that ``robot_points="gripper"`` keeps in the cloud."""
REST_QPOS = np.array([0.0, np.pi / 8, 0.0, -np.pi * 5 / 8, 0.0, np.pi * 3 / 4, -np.pi / 4, 0.04, 0.04])
"""Arm rest configuration (ManiSkill's wrist-camera Panda rest pose), gripper open."""
BASE_POSE = sapien.Pose(ROBOT_BASE_POSITION)
"""Robot base on ManiSkill's table scene: behind the workspace, table top at z = 0."""


def decimate_glb(source: Path, target: Path, fraction: float = LOWPOLY_FACE_FRACTION) -> int:
    """Write a decimated copy of a glTF mesh, one flat-coloured part per source material; returns triangles."""
    import trimesh

    scene = trimesh.load(source, force="scene")
    out = trimesh.Scene()
    total = 0
    for index, mesh in enumerate(scene.dump()):
        colour = _base_colour(mesh)
        # glTF parts are triangle soups split at UV seams: weld them, or decimation shreds the surface
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
        faces = len(mesh.faces)
        if faces > LOWPOLY_MIN_FACES:
            target_faces = min(LOWPOLY_MAX_FACES, max(LOWPOLY_MIN_FACES, int(faces * fraction)))
            decimated = mesh.simplify_quadric_decimation(face_count=target_faces)
            if len(decimated.faces) > 2 * target_faces:
                # many tiny disconnected pieces (the D415 model) stall decimation: use the hull's shape
                decimated = mesh.convex_hull.simplify_quadric_decimation(face_count=target_faces)
            mesh = decimated
        mesh.visual = trimesh.visual.TextureVisuals(
            material=trimesh.visual.material.PBRMaterial(baseColorFactor=colour, metallicFactor=0.0,
                                                         roughnessFactor=0.6)
        )
        out.add_geometry(mesh, geom_name=f"part{index}")
        total += len(mesh.faces)
    out.export(target)
    return total


def _base_colour(mesh) -> np.ndarray:
    material = getattr(mesh.visual, "material", None)
    colour = getattr(material, "baseColorFactor", None)
    if colour is None and hasattr(mesh.visual, "main_color"):
        colour = mesh.visual.main_color
    if colour is None:
        raise ValueError(f"visual part without a colour: {mesh}")
    return np.asarray(colour, dtype=np.uint8)


def lowpoly_panda_urdf(root: Path | None = None) -> Path:
    """Path of the decimated-visual Panda URDF, generating it (atomically) on first use."""
    root = (root or cache_dir()) / f"panda_lowpoly_{int(LOWPOLY_FACE_FRACTION * 1000)}_{LOWPOLY_MAX_FACES}"
    urdf = root / "panda_v3_lowpoly.urdf"
    if urdf.exists():
        return urdf
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".panda_lowpoly_", dir=root.parent))
    text = FULL_URDF.read_text()
    (staging / "visual").mkdir()
    # every visual mesh: the arm's glTF parts and the wrist camera's 425k-triangle D415 model
    visuals = re.findall(r'<visual>.*?filename="([^"]+)"', text, flags=re.S)
    for mesh_path in sorted(set(visuals)):
        name = Path(mesh_path).with_suffix(".glb").name
        decimate_glb(PANDA_DIR / mesh_path, staging / "visual" / name)
        text = text.replace(f'filename="{mesh_path}"', f'filename="visual/{name}"')
    # collision meshes and the camera mount stay ManiSkill's files, linked under the same relative paths
    # (mplib resolves mesh paths relative to the URDF only)
    (staging / "franka_description" / "meshes").mkdir(parents=True)
    (staging / "franka_description" / "meshes" / "collision").symlink_to(
        PANDA_DIR / "franka_description" / "meshes" / "collision")
    (staging / "realsense2_description").symlink_to(PANDA_DIR / "realsense2_description")
    (staging / urdf.name).write_text(text)
    shutil.copy(FULL_URDF.with_suffix(".srdf"), staging / urdf.with_suffix(".srdf").name)
    try:
        staging.rename(root)
    except OSError:  # another process won the race; its copy is identical
        shutil.rmtree(staging, ignore_errors=True)
    return urdf


_PARSED_ROBOTS: dict[tuple, object] = {}
"""Parsed robot descriptions (ManiSkill articulation builders) per URDF and loader setting, for this process."""
_CONTROLLER_CONFIGS: dict[type, dict] = {}
"""Every control mode's config per robot class, as ManiSkill's Panda makes them, never handed out."""


class _ControllerConfigs(Mapping):
    """A robot's control-mode configs, each deep-copied only when asked for: ManiSkill mutates the config it builds a
    controller from, and its Panda deep-copies all of its modes on every access (twice per scene build)."""

    def __init__(self, pristine: dict):
        self._pristine = pristine

    def __getitem__(self, mode: str):
        return deepcopy_dict({mode: self._pristine[mode]})[mode]

    def __iter__(self):
        return iter(self._pristine)

    def __len__(self) -> int:
        return len(self._pristine)


class _SugarPandaBase(PandaWristCam):
    @property
    def _controller_configs(self):
        if type(self) not in _CONTROLLER_CONFIGS:
            _CONTROLLER_CONFIGS[type(self)] = super()._controller_configs
        return _ControllerConfigs(_CONTROLLER_CONFIGS[type(self)])

    def _load_articulation(self, initial_pose=None):
        """ManiSkill's robot loading with the parsed URDF kept for the process: the env rebuilds its scene at every
        reset after an episode (``KeystepEnv.reset``), and parsing the URDF again was ~14 of ~37 ms of a rebuild.
        A builder holds only descriptions (links, joints, shape files, materials); every ``build`` makes new
        entities in the builder's current scene, so a rebuilt scene gets the same robot as a fresh one."""
        if self.build_separate or self.mjcf_path is not None or self.urdf_path is None:
            super()._load_articulation(initial_pose)
            return
        key = (str(self.urdf_path), self.uid, self._agent_idx, self.fix_root_link, self.load_multiple_collisions,
               self.disable_self_collisions, repr(self.urdf_config))
        builder = _PARSED_ROBOTS.get(key)
        if builder is None:
            loader = self.scene.create_urdf_loader()
            loader.name = self.uid if self._agent_idx is None else f"{self.uid}-agent-{self._agent_idx}"
            loader.fix_root_link = self.fix_root_link
            loader.load_multiple_collisions_from_file = self.load_multiple_collisions
            loader.disable_self_collisions = self.disable_self_collisions
            if self.urdf_config is not None:
                urdf_config = sapien_utils.parse_urdf_config(self.urdf_config)
                sapien_utils.check_urdf_config(urdf_config)
                sapien_utils.apply_urdf_config(loader, urdf_config)
            builder = _PARSED_ROBOTS[key] = loader.parse(format_path(str(self.urdf_path)))["articulation_builders"][0]
        builder.scene = self.scene
        builder.scene_idxs = None  # every sub-scene of the new scene
        builder.initial_pose = initial_pose
        self.robot = builder.build()
        builder.scene = None  # the kept builder must not keep a closed env's scene (and its renderer) alive
        self.robot_link_names = [link.name for link in self.robot.get_links()]

    @property
    def _sensor_configs(self):
        # the wrist camera; its resolution is overridden by the env's observation config
        return [
            CameraConfig(uid=WRIST_CAMERA_UID, pose=sapien.Pose(), width=128, height=128, fov=np.pi / 2,
                         near=0.01, far=10.0, mount=self.robot.links_map["camera_link"])
        ]


@register_agent()
class SugarPanda(_SugarPandaBase):
    """Wrist-camera Panda with the decimated visual mesh (default)."""

    uid = "sugar_panda"

    @property
    def urdf_path(self) -> str:
        return str(lowpoly_panda_urdf())


@register_agent()
class SugarPandaFullMesh(_SugarPandaBase):
    """Wrist-camera Panda with ManiSkill's full visual mesh (135k triangles, 3-5x slower to render on a CPU)."""

    uid = "sugar_panda_full"
    urdf_path = str(FULL_URDF)


ROBOT_UIDS = {"lowpoly": SugarPanda.uid, "full": SugarPandaFullMesh.uid}
