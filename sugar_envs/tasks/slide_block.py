"""Slide block to target.

**Task description:** push the block across the table onto the green target square with the closed gripper.
The target is a visual-only pad on the table (no collision), thick enough (``TARGET_THICKNESS``) that its top
stays above the table cut, so the observation drops the table as every other task does.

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

from sugar_envs.actions import keystep
from sugar_envs.approach import open_fingers_clear
from sugar_envs.assets import yaw_pose
from sugar_envs.base_task import SugarTaskEnv
from sugar_envs.geometry import heading, tool_yaw, top_down_quat, wrap_quarter_turn
from sugar_envs.registry import Variations, register_task

BLOCK_HALF_SIZE = 0.0225
BLOCK_COLOUR = (0.9, 0.1, 0.1, 1.0)
TARGET_HALF_SIZE = 0.035
"""Half side (m) of the green target square."""
TARGET_THICKNESS = 0.012
"""Height (m) of the target pad: above the observation's table cut (5 mm) by more than a voxel, so the pad is seen
with the table removed. v0 kept the table to show a 1 mm patch, and the table then took about 87% of the cloud's
points and the block about 24 of 4096."""
TARGET_COLOUR = (0.0, 0.8, 0.0, 1.0)
PUSH_DISTANCE = 0.1
"""Block centre to target centre (m) at reset."""
TASK_LOW = (-0.09, -0.12)
TASK_HIGH = (-0.03, 0.12)
"""Workspace box (m) of the midpoint between block and target."""
SUCCESS_DISTANCE = 0.025
ON_TABLE_HEIGHT = BLOCK_HALF_SIZE + 0.01
PUSH_HEIGHT = 0.02
"""Tool-centre height (m) while pushing: low on the block's face, the hand stays above the block."""
PUSHER_HALF_WIDTH = 0.02
"""Half thickness (m) of the closed fingers along the push plus the block's coasting once the push stops: the
expert stops the tool this far plus half the block short of the target centre."""
BEHIND_DISTANCES = np.arange(0.06, 0.181, 0.01)
"""Candidate distances (m) of the start point behind the block centre; the expert takes the first that clears."""
APPROACH_CLEARANCE = 0.01
"""Margin (m) the approach keeps from the block, above and sideways."""


@register_task(
    "SugarSlideBlock-v1",
    keystep_limit=2,
    variations=Variations.single(),
    instructions=("slide the block to target", "slide the block onto the target",
                  "push the block until it is sitting on top of the target", "slide the block towards the green target",
                  "cover the target with the block by pushing the block in its direction"),
)
class SlideBlock(SugarTaskEnv):
    def build_objects(self) -> None:
        self.block = actors.build_cube(self.scene, BLOCK_HALF_SIZE, color=list(BLOCK_COLOUR), name="block",
                                       initial_pose=sapien.Pose(p=[0, 0.3, BLOCK_HALF_SIZE]))
        builder = self.scene.create_actor_builder()
        builder.add_box_visual(half_size=[TARGET_HALF_SIZE, TARGET_HALF_SIZE, TARGET_THICKNESS / 2],
                               material=sapien.render.RenderMaterial(base_color=list(TARGET_COLOUR)))
        builder.initial_pose = sapien.Pose(p=[0.1, 0.3, TARGET_THICKNESS / 2])
        self.target = builder.build_kinematic(name="target")

    def place_objects(self) -> None:
        centre = self.rng.uniform(TASK_LOW, TASK_HIGH)
        yaw = self.rng.uniform(-np.pi, np.pi)
        half_push = PUSH_DISTANCE / 2 * heading(yaw)
        self.block.set_pose(yaw_pose([*(centre - half_push), BLOCK_HALF_SIZE], yaw))
        self.target.set_pose(yaw_pose([*(centre + half_push), TARGET_THICKNESS / 2], yaw))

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
        tool, yaw = self.tcp_position(), tool_yaw(self.agent.tcp.pose.q[0].cpu().numpy())
        push_yaw = yaw + wrap_quarter_turn(np.arctan2(direction[1], direction[0]) - yaw)

        def start(distance: float) -> np.ndarray:
            return np.array([*(block[:2] - distance * direction), PUSH_HEIGHT])

        # the block's corners reach sqrt(2) half sides from its centre
        behind = next((d for d in BEHIND_DISTANCES
                       if open_fingers_clear(tool, yaw, start(d), push_yaw, block, np.sqrt(2) * BLOCK_HALF_SIZE,
                                             2 * BLOCK_HALF_SIZE, APPROACH_CLEARANCE)),
                      BEHIND_DISTANCES[-1])
        end = target[:2] - (BLOCK_HALF_SIZE + PUSHER_HALF_WIDTH) * direction
        quat = top_down_quat(push_yaw)
        return [
            keystep(start(behind), quat, gripper_open=False),
            keystep([*end, PUSH_HEIGHT], quat, gripper_open=False),
        ]
