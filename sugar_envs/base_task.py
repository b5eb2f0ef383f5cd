"""The ManiSkill side shared by every task: table scene, Panda, cameras, and helpers tasks reuse.

A task subclasses ``SugarTaskEnv`` and implements ``_load_scene`` (calling ``super()._load_scene`` first),
``_initialize_episode`` (idem), ``evaluate`` (a dict with ``success``) and ``expert_keysteps`` (the keystep
actions of a successful episode, computed from privileged state right after reset).
Variations arrive as ``options["variation"]`` at reset.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from transforms3d.quaternions import qmult

from sugar_envs.cameras import shoulder_camera_configs
from sugar_envs.colors import COLOURS
from sugar_envs.robot import BASE_POSE, REST_QPOS, ROBOT_UIDS

DOWN_QUAT = np.array([0.0, 1.0, 0.0, 0.0])
"""Tool pointing straight down (w x y z), fingers closing along world y (the rest pose is a quarter turn from it:
``top_down_quat(pi / 2)``)."""


def top_down_quat(yaw: float) -> np.ndarray:
    """Tool pointing down, rotated by ``yaw`` (rad) about the world z axis, as w x y z."""
    half = yaw / 2.0
    yaw_q = np.array([np.cos(half), 0.0, 0.0, np.sin(half)])
    return qmult(yaw_q, DOWN_QUAT)


def keystep(position, quaternion, gripper_open: bool) -> np.ndarray:
    """One keystep action: position (3), quaternion w x y z (4), openness (1)."""
    return np.concatenate([np.asarray(position, float), np.asarray(quaternion, float),
                           [1.0 if gripper_open else 0.0]]).astype(np.float32)


def sample_separated(rng: np.random.RandomState, count: int, low, high, min_distance: float,
                     max_tries: int = 1000) -> np.ndarray:
    """``count`` points uniform in the box [low, high], pairwise at least ``min_distance`` apart."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    points: list[np.ndarray] = []
    for _ in range(max_tries):
        candidate = rng.uniform(low, high)
        if all(np.linalg.norm(candidate - p) >= min_distance for p in points):
            points.append(candidate)
            if len(points) == count:
                return np.stack(points)
    raise RuntimeError(f"could not place {count} points {min_distance} m apart in {low}..{high}")


def set_actor_colour(actor, rgb) -> None:
    """Recolour every render shape of a (single-scene) ManiSkill actor."""
    rgba = [*map(float, rgb), 1.0]
    for entity in actor._objs:
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in body.render_shapes:
            for part in shape.parts if hasattr(shape, "parts") else [shape]:
                part.material.set_base_color(rgba)


def other_colour_indices(rng: np.random.RandomState, exclude: int, count: int, pool: int = len(COLOURS)):
    """``count`` distinct colour indices from ``range(pool)``, none equal to ``exclude``."""
    choices = [i for i in range(pool) if i != exclude]
    return [int(i) for i in rng.choice(choices, size=count, replace=False)]


class SugarTaskEnv(BaseEnv):
    """Table scene with the wrist-camera Panda and the two shoulder cameras; single env, CPU or GPU."""

    SUPPORTED_ROBOTS = list(ROBOT_UIDS.values())
    SUPPORTED_REWARD_MODES = ("sparse", "none")
    spec = None  # set by sugar_envs.registry.register_task

    def __init__(self, *args, robot_uids: str = ROBOT_UIDS["lowpoly"], image_size: int = 128,
                 shader_pack: str = "minimal", **kwargs):
        self.image_size = image_size
        self.shader_pack = shader_pack
        self.variation = 0
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self):
        return shoulder_camera_configs(self.image_size, self.shader_pack)

    def _load_agent(self, options: dict):
        super()._load_agent(options, BASE_POSE)

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=0.0)
        self.table_scene.build()

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        variation = int(options.get("variation", 0))
        if not 0 <= variation < self.spec.num_variations:
            raise ValueError(f"{self.spec.id}: variation must be in [0, {self.spec.num_variations}), "
                             f"got {variation}")
        self.variation = variation
        self.table_scene.initialize(env_idx)
        self.agent.reset(REST_QPOS[None])
        self.agent.robot.set_pose(BASE_POSE)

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
        colour = COLOURS[self.variation].name
        return [template.format(c=colour) for template in self.spec.instruction_templates]

    def expert_keysteps(self) -> list[np.ndarray]:
        raise NotImplementedError

    def evaluate(self) -> dict:
        raise NotImplementedError
