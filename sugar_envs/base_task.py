"""The ManiSkill side shared by every task: table scene, Panda, cameras, and helpers tasks reuse.

``SugarTaskEnv`` owns ManiSkill's scene and episode hooks. Once ManiSkill has loaded the robot, it builds the
table, then calls the task's ``build_objects``. At each reset it checks the variation (``options["variation"]``),
puts the table and the robot at rest, then calls the task's ``place_objects``, which draws the episode's
randomisation from ``self.rng``. A task implements those two, ``evaluate`` (a dict with ``success``) and
``expert_keysteps`` (the keystep actions of a successful episode, computed from privileged state right after
reset); its instructions come from its ``TaskSpec``, filled with the words of the current variation.
"""

from __future__ import annotations

import gc

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.scene_builder.table import TableSceneBuilder

from sugar_envs.cameras import shoulder_camera_configs
from sugar_envs.collection import collect_after_close
from sugar_envs.ground import kept_floor_visual
from sugar_envs.registry import TaskSpec
from sugar_envs.render_lut import skip_brdf_lut
from sugar_envs.robot import BASE_POSE, REST_QPOS, ROBOT_UIDS


def set_actor_colour(actor, rgb) -> None:
    """Recolour every render shape of a (single-scene) ManiSkill actor."""
    rgba = [*map(float, rgb), 1.0]
    for entity in actor._objs:
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in body.render_shapes:
            for part in shape.parts if hasattr(shape, "parts") else [shape]:
                part.material.set_base_color(rgba)


def set_drawn(actor, drawn: bool) -> None:
    """Draw a (single-scene) ManiSkill actor in the cameras' pictures or not; its collision shapes stay."""
    for entity in actor._objs:
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        if drawn:
            body.enable()
        else:
            body.disable()


def to_yaw_frame(offset: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """(B, 3) world-frame offsets expressed in a frame turned by ``yaw`` (rad) about the z axis."""
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([cos * offset[:, 0] + sin * offset[:, 1], -sin * offset[:, 0] + cos * offset[:, 1],
                        offset[:, 2]], dim=1)


class SugarTaskEnv(BaseEnv):
    """Table scene with the wrist-camera Panda and the two shoulder cameras; single env, CPU or GPU."""

    SUPPORTED_ROBOTS = list(ROBOT_UIDS.values())
    SUPPORTED_REWARD_MODES = ("sparse", "none")
    task_spec: TaskSpec | None = None  # set by register_task (not ``spec``: gymnasium.make sets that one)

    def __init__(self, *args, robot_uids: str = ROBOT_UIDS["lowpoly"], image_size: int = 128,
                 shader_pack: str = "minimal", lowest_observed_z: float | None = None, **kwargs):
        """``lowest_observed_z`` (m, world): no point below it is ever used (the observation's crop box starts
        there), so a floor below it is not drawn; None draws it (for pictures)."""
        self.image_size = image_size
        self.shader_pack = shader_pack
        self.lowest_observed_z = lowest_observed_z
        self.variation = 0
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    REBUILDS_PER_COLLECTION = 25
    """On the CPU backend, ``_clear`` runs a full garbage collection once per this many scene rebuilds."""

    def _clear(self):
        """ManiSkill's ``_clear`` (drop the scene, agent and sensors) without its ``gc.collect()`` on every call:
        in a process that holds torch, that collection costs ~170 ms, five times the rest of a reset, and the env
        rebuilds the scene at every reset after an episode (``KeystepEnv.reset``). An old scene's reference cycles
        hold ~1 MB, so a full collection every ``REBUILDS_PER_COLLECTION`` rebuilds bounds them; GPU backends
        collect every time, as ManiSkill does, to release device memory."""
        self._clears = getattr(self, "_clears", 0) + 1
        self._close_viewer()
        self.agent = None
        self._sensors = dict()
        self._human_render_cameras = dict()
        self.scene = None
        self._hidden_objects = []
        if self._clears % self.REBUILDS_PER_COLLECTION == 0 or "cuda" in str(getattr(self, "device", "cpu")):
            gc.collect()

    def close(self):
        super().close()
        collect_after_close()  # what the skipped rebuild collections left

    @property
    def _default_sensor_configs(self):
        return shoulder_camera_configs(self.image_size, self.shader_pack)

    def _setup_sensors(self, options: dict):
        super()._setup_sensors(options)
        if self.shader_pack == "minimal":
            for sensor in self._sensors.values():
                for camera in sensor.camera._render_cameras:
                    skip_brdf_lut(camera)

    def _load_agent(self, options: dict):
        super()._load_agent(options, BASE_POSE)

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=0.0)
        with kept_floor_visual():
            self.table_scene.build()
        floor_z = -self.table_scene.table_height
        if self.lowest_observed_z is not None and floor_z < self.lowest_observed_z:
            # every floor pixel would be cropped away, and its 20k-triangle mesh costs about a fifth of the render
            set_drawn(self.table_scene.ground, False)
        self.build_objects()

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        spec = self.task_spec
        variation = int(options.get("variation", 0))
        if not 0 <= variation < spec.num_variations:
            raise ValueError(f"{spec.id}: variation must be in [0, {spec.num_variations}), got {variation}")
        self.variation = variation
        self.table_scene.initialize(env_idx)
        self.agent.reset(REST_QPOS[None])
        self.agent.robot.set_pose(BASE_POSE)
        self.place_objects()

    def build_objects(self) -> None:
        """Build the task's actors and articulations into ``self.scene`` (once, after the table and robot)."""
        raise NotImplementedError

    def place_objects(self) -> None:
        """Pose (and colour) the task's objects for a new episode, drawing from ``self.rng`` (single scene)."""
        raise NotImplementedError

    @property
    def rng(self) -> np.random.RandomState:
        """The episode's random generator (seeded by ManiSkill from the reset seed)."""
        return self._episode_rng

    def tcp_position(self) -> np.ndarray:
        return self.agent.tcp.pose.p[0].cpu().numpy().astype(float)

    def actor_position(self, actor) -> np.ndarray:
        return actor.pose.p[0].cpu().numpy().astype(float)

    def instructions(self) -> list[str]:
        """Every paraphrase of the instruction for the current variation (the first is the evaluation one)."""
        return self.task_spec.instructions(self.variation)

    def expert_keysteps(self) -> list[np.ndarray]:
        raise NotImplementedError

    def evaluate(self) -> dict:
        raise NotImplementedError
