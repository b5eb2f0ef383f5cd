"""Slide block to target.

**Task description:** push the block across the table onto the green target square with the closed gripper.
The target is a flat visual-only patch on the table (no collision), so the observation keeps the table points.

**Instructions:** "slide the block to target" / "slide the block onto the target" / "push the block until it is
sitting on top of the target" / "slide the block towards the green target" / "cover the target with the block
by pushing the block in its direction".

**Randomisations:** the task (block and target, ``PUSH_DISTANCE`` apart) is placed at a uniform spot of
``TASK_LOW``..``TASK_HIGH`` with a uniform z-rotation in ±pi; one variation.

**Success conditions:** the block's centre is within ``SUCCESS_DISTANCE`` of the target centre (horizontally)
and the block rests on the table (its centre below ``ON_TABLE_HEIGHT``).

**Keysteps (expert):** 1. behind the block at pushing height, on the far side from the target, closing the
gripper (far enough back that the arm's straight approach passes above the block); 2. push straight through
until the block's centre is over the target.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from transforms3d.euler import euler2quat

from sugar_envs.base_task import SugarTaskEnv, keystep, top_down_quat
from sugar_envs.registry import register_task

BLOCK_HALF_SIZE = 0.0225
BLOCK_COLOUR = (0.9, 0.1, 0.1, 1.0)
TARGET_HALF_SIZE = 0.035
"""Half side (m) of the green target square."""
TARGET_THICKNESS = 0.001
TARGET_COLOUR = (0.0, 0.8, 0.0, 1.0)
PUSH_DISTANCE = 0.12
"""Block centre to target centre (m) at reset."""
TASK_LOW = (-0.1, -0.12)
TASK_HIGH = (-0.04, 0.12)
"""Workspace box (m) of the midpoint between block and target."""
SUCCESS_DISTANCE = 0.025
ON_TABLE_HEIGHT = BLOCK_HALF_SIZE + 0.01
PUSH_HEIGHT = 0.02
"""Tool-centre height (m) while pushing: low on the block's face, the hand stays above the block."""
PUSHER_HALF_WIDTH = 0.02
"""Half thickness (m) of the closed fingers along the push plus the block's coasting once the push stops: the
expert stops the tool this far plus half the block short of the target centre."""
BEHIND_DISTANCES = np.arange(0.06, 0.151, 0.01)
"""Candidate distances (m) of the start point behind the block centre; the expert takes the first that clears."""
APPROACH_CLEARANCE = 0.01
"""Margin (m) the approach keeps from the block, above and sideways."""
OPEN_FINGER_REACH = 0.05
"""Half span (m) of the open fingertips along the tool's y axis (8 cm opening plus the fingers)."""


@register_task(
    "SugarSlideBlock-v0",
    keystep_limit=2,
    variations=1,
    keep_table=True,
    instructions=("slide the block to target", "slide the block onto the target",
                  "push the block until it is sitting on top of the target", "slide the block towards the green target",
                  "cover the target with the block by pushing the block in its direction"),
)
class SlideBlock(SugarTaskEnv):
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.block = actors.build_cube(self.scene, BLOCK_HALF_SIZE, color=list(BLOCK_COLOUR), name="block",
                                       initial_pose=sapien.Pose(p=[0, 0.3, BLOCK_HALF_SIZE]))
        builder = self.scene.create_actor_builder()
        builder.add_box_visual(half_size=[TARGET_HALF_SIZE, TARGET_HALF_SIZE, TARGET_THICKNESS / 2],
                               material=sapien.render.RenderMaterial(base_color=list(TARGET_COLOUR)))
        builder.initial_pose = sapien.Pose(p=[0.1, 0.3, TARGET_THICKNESS / 2])
        self.target = builder.build_kinematic(name="target")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        centre = self.rng.uniform(TASK_LOW, TASK_HIGH)
        yaw = self.rng.uniform(-np.pi, np.pi)
        half_push = PUSH_DISTANCE / 2 * np.array([np.cos(yaw), np.sin(yaw)])
        quat = euler2quat(0, 0, yaw)
        self.block.set_pose(sapien.Pose(p=[*(centre - half_push), BLOCK_HALF_SIZE], q=quat))
        self.target.set_pose(sapien.Pose(p=[*(centre + half_push), TARGET_THICKNESS / 2], q=quat))

    def evaluate(self) -> dict:
        offset = torch.linalg.norm(self.block.pose.p[:, :2] - self.target.pose.p[:, :2], dim=1)
        on_table = self.block.pose.p[:, 2] < ON_TABLE_HEIGHT
        return {"success": (offset < SUCCESS_DISTANCE) & on_table, "offset": offset}

    def expert_keysteps(self) -> list[np.ndarray]:
        block = self.actor_position(self.block)
        target = self.actor_position(self.target)
        direction = (target - block)[:2] / np.linalg.norm((target - block)[:2])
        # a flat side of the closed fingers square to the push (their outline is about square), turned as
        # little as possible: small turns keep the arm's reach and the screw path near a straight line
        yaw = tool_yaw(self.agent.tcp.pose.q[0].cpu().numpy())
        push_yaw = yaw + wrap_quarter_turn(np.arctan2(direction[1], direction[0]) - yaw)
        behind = next((d for d in BEHIND_DISTANCES
                       if self._approach_clears(block, block[:2] - d * direction, yaw, push_yaw)),
                      BEHIND_DISTANCES[-1])
        end = target[:2] - (BLOCK_HALF_SIZE + PUSHER_HALF_WIDTH) * direction
        quat = top_down_quat(push_yaw)
        return [
            keystep([*(block[:2] - behind * direction), PUSH_HEIGHT], quat, gripper_open=False),
            keystep([*end, PUSH_HEIGHT], quat, gripper_open=False),
        ]

    def _approach_clears(self, block: np.ndarray, start_xy: np.ndarray, yaw: float, goal_yaw: float) -> bool:
        """Whether the open fingers, on the planner's screw path from the tool's pose down to ``start_xy``, miss
        the block."""
        tool = self.tcp_position()
        goal = np.array([*start_xy, PUSH_HEIGHT])
        fractions = np.linspace(0.0, 1.0, 50)
        path = screw_path(tool, yaw, goal, goal_yaw, fractions)
        low = path[:, 2] < 2 * BLOCK_HALF_SIZE + APPROACH_CLEARANCE
        # fingertips span the tool's y axis; the block's corners reach sqrt(2) half sides from its centre
        finger_angle = yaw + fractions * (goal_yaw - yaw) + np.pi / 2
        finger_axis = np.stack([np.cos(finger_angle), np.sin(finger_angle)], axis=1)
        offset = block[:2] - path[:, :2]
        along = np.clip(np.sum(offset * finger_axis, axis=1), -OPEN_FINGER_REACH, OPEN_FINGER_REACH)
        gap = np.linalg.norm(offset - along[:, None] * finger_axis, axis=1)
        near = gap < np.sqrt(2) * BLOCK_HALF_SIZE + APPROACH_CLEARANCE
        return not np.any(low & near)


def wrap_quarter_turn(angle: float) -> float:
    """Angle folded into [-pi/4, pi/4)."""
    return (angle + np.pi / 4) % (np.pi / 2) - np.pi / 4


def tool_yaw(quat) -> float:
    """Yaw (rad) of a top-down tool orientation (w x y z): the angle of its x axis in the world xy plane."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


def screw_path(start: np.ndarray, start_yaw: float, goal: np.ndarray, goal_yaw: float,
               fractions: np.ndarray) -> np.ndarray:
    """(F, 3) tool positions of a screw motion (constant twist, as mplib's screw planner) turning the tool by
    ``goal_yaw - start_yaw`` about a vertical axis: an arc about the axis, with a linear height change."""
    turn = goal_yaw - start_yaw
    heights = start[2] + fractions * (goal[2] - start[2])
    if abs(turn) < 1e-6:
        return np.column_stack([start[:2] + fractions[:, None] * (goal[:2] - start[:2]), heights])
    rotation = rotation_2d(turn)
    # the fixed point c of the planar motion: goal = c + R (start - c)
    centre = np.linalg.solve(np.eye(2) - rotation, goal[:2] - rotation @ start[:2])
    points = np.stack([centre + rotation_2d(turn * f) @ (start[:2] - centre) for f in fractions])
    return np.column_stack([points, heights])


def rotation_2d(angle: float) -> np.ndarray:
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
