"""Put knife on chopping board.

**Task description:** a kitchen knife (thin steel blade, wooden handle) stands blade down in the slot of a knife
block; slide it out and lay it flat on the chopping board, a wooden slab next to the block.

**Instructions:** "put the knife on the chopping board" / "slide the knife out of the knife block and put it down
on the chopping board" / "place the knife on the chopping board" / "pick up the knife and leave it on the chopping
board" / "move the knife from the holder to the chopping board".

**Randomisations:** the task (block with the knife, and board) is placed with its centre uniform in
``TASK_LOW``..``TASK_HIGH`` and a uniform z-rotation in [-pi, pi); block and board are ``BOARD_DISTANCE`` apart.

**Success conditions:** the knife's middle is over the board (inside its footprint less ``BOARD_MARGIN``) and
less than ``RESTING_HEIGHT`` above the board top, AND the knife is not grasped.

**Keysteps (expert):** 1. behind and above the handle, gripper horizontal, open (approaching whichever handle side faces
the robot most); 2. at the handle, close; 3. lift the knife straight up out of the block; 4. over the board,
gripper pitched to point down so the knife lies along the board, release.
"""

from __future__ import annotations

import numpy as np
import torch

from sugar_envs.actions import keystep
from sugar_envs.assets import add_box, grip_material, new_builder, yaw_pose
from sugar_envs.base_task import SugarTaskEnv, to_yaw_frame
from sugar_envs.geometry import (
    MIN_APPROACH_OFFSET,
    ROBOT_BASE_POSITION,
    approach_offset,
    camera_up_for,
    horizontal_quat,
    rotate_z,
    top_down_quat,
)
from sugar_envs.registry import Variations, register_task

BLADE_HALF = (0.0015, 0.0125, 0.06)
"""Blade half sizes (m): thickness along the knife's x, width along y, length along z (the knife's axis)."""
HANDLE_HALF = (0.006, 0.01, 0.05)
STEEL_DENSITY = 7800.0
HANDLE_DENSITY = 800.0
KNIFE_MIDDLE = BLADE_HALF[2] + HANDLE_HALF[2]
"""Distance (m) from the blade tip to the knife's middle, the origin of the knife frame."""
HANDLE_CENTRE = 2 * BLADE_HALF[2] + HANDLE_HALF[2] - KNIFE_MIDDLE
"""Handle centre on the knife axis (m, knife frame)."""

SLOT_HALF = (0.004, 0.017)
"""Inner half sizes (m) of the block's slot: a few mm of play around the blade."""
BLOCK_WALL = 0.025
BLOCK_FLOOR = 0.01
BLOCK_HEIGHT = 0.11

BOARD_HALF = (0.15, 0.1, 0.01)
BOARD_DISTANCE = 0.23
"""Distance (m) between the block and the board centre, along the task frame's y axis."""
TASK_LOW = (-0.08, -0.08)
TASK_HIGH = (0.04, 0.08)

BOARD_MARGIN = 0.01
RESTING_HEIGHT = 0.015
"""Largest height (m) of the knife's middle above the board top that counts as lying on it."""

PRE_GRASP_DISTANCE = 0.1
"""Distance (m) of the pre-grasp from the handle, back along the horizontal approach."""
PRE_GRASP_RISE = 0.08
"""Height (m) of the pre-grasp above the handle: the arm reaches it clear of the knife, then slides down and in
(the open fingers pass either side of the handle)."""
LIFT_CLEARANCE = 0.12
"""Height (m) of the blade tip above the block once lifted."""
PLACE_SHIFT = 0.04
"""The knife's middle is put this far (m) from the board centre towards the robot's base, easier to reach."""
RELEASE_HEIGHT = 0.016
"""Height (m) of the tool above the board top when the gripper opens (fingertips and blade edge just clear)."""


@register_task(
    "SugarPutKnife-v0",
    keystep_limit=4,
    variations=Variations.single(),
    instructions=("put the knife on the chopping board",
                  "slide the knife out of the knife block and put it down on the chopping board",
                  "place the knife on the chopping board", "pick up the knife and leave it on the chopping board",
                  "move the knife from the holder to the chopping board"),
)
class PutKnife(SugarTaskEnv):
    def build_objects(self) -> None:
        self.knife = self._build_knife()
        self.block = self._build_block()
        board = new_builder(self.scene, (0, -0.3, BOARD_HALF[2]))
        add_box(board, BOARD_HALF, (0, 0, 0), (0.85, 0.68, 0.45))
        self.board = board.build_kinematic(name="chopping_board")

    def _build_knife(self):
        builder = new_builder(self.scene, (0, 0.3, 0.2))
        material = grip_material()
        add_box(builder, BLADE_HALF, (0, 0, BLADE_HALF[2] - KNIFE_MIDDLE), (0.78, 0.8, 0.82), STEEL_DENSITY,
                material=material)
        add_box(builder, HANDLE_HALF, (0, 0, HANDLE_CENTRE), (0.2, 0.1, 0.05), HANDLE_DENSITY,
                material=material)
        return builder.build(name="knife")

    def _build_block(self):
        builder = new_builder(self.scene, (0.3, 0.3, 0))
        wood = (0.45, 0.28, 0.15)
        outer = (SLOT_HALF[0] + BLOCK_WALL, SLOT_HALF[1] + BLOCK_WALL)
        add_box(builder, (*outer, BLOCK_FLOOR / 2), (0, 0, BLOCK_FLOOR / 2), wood)
        wall_half_height = (BLOCK_HEIGHT - BLOCK_FLOOR) / 2
        wall_z = BLOCK_FLOOR + wall_half_height
        for sign in (-1, 1):
            add_box(builder, (BLOCK_WALL / 2, outer[1], wall_half_height),
                    (sign * (SLOT_HALF[0] + BLOCK_WALL / 2), 0, wall_z), wood)
            add_box(builder, (SLOT_HALF[0], BLOCK_WALL / 2, wall_half_height),
                    (0, sign * (SLOT_HALF[1] + BLOCK_WALL / 2), wall_z), wood)
        return builder.build_kinematic(name="knife_block")

    def place_objects(self) -> None:
        centre = self.rng.uniform(TASK_LOW, TASK_HIGH)
        self.task_yaw = self.rng.uniform(-np.pi, np.pi)
        half_offset = rotate_z([0.0, BOARD_DISTANCE / 2], self.task_yaw)
        block_xy, board_xy = centre - half_offset, centre + half_offset
        self.block.set_pose(yaw_pose([*block_xy, 0.0], self.task_yaw))
        self.board.set_pose(yaw_pose([*board_xy, BOARD_HALF[2]], self.task_yaw))
        # blade tip on the slot floor, knife upright, blade plane across the block's x axis
        self.knife.set_pose(yaw_pose([*block_xy, BLOCK_FLOOR + KNIFE_MIDDLE], self.task_yaw))

    def evaluate(self) -> dict:
        offset = self.knife.pose.p - self.board.pose.p
        local = to_yaw_frame(offset, torch.as_tensor(self.task_yaw, dtype=offset.dtype))
        over = ((local[:, 0].abs() < BOARD_HALF[0] - BOARD_MARGIN)
                & (local[:, 1].abs() < BOARD_HALF[1] - BOARD_MARGIN))
        resting = offset[:, 2] - BOARD_HALF[2] < RESTING_HEIGHT
        released = ~self.agent.is_grasping(self.knife)
        return {"success": over & resting & released, "over_board": over, "resting": resting,
                "released": released}

    def expert_keysteps(self) -> list[np.ndarray]:
        knife = self.actor_position(self.knife)
        board = self.actor_position(self.board)
        handle = knife + [0, 0, HANDLE_CENTRE]
        # the handle is pinched across either pair of its sides: of the four horizontal approaches take the one
        # nearest the base-to-knife line that the screw motion still reaches
        sides = [rotate_z(axis, self.task_yaw) for axis in ([1.0, 0, 0], [0, 1.0, 0])]
        candidates = [sign * side for side in sides for sign in (1, -1)]
        offsets = [abs(approach_offset(c, handle)) for c in candidates]
        approach = min((c for c, o in zip(candidates, offsets, strict=True) if o >= MIN_APPROACH_OFFSET),
                       key=lambda c: abs(approach_offset(c, handle)))
        grasp_quat = horizontal_quat(approach, handle)
        lift = handle + [0, 0, BLOCK_HEIGHT + LIFT_CLEARANCE - BLOCK_FLOOR]
        # pitched down about the fingers' axis, the knife lies along the approach with the blade behind the
        # handle (flat, or on its edge from where it tips flat): put its middle near the board centre
        yaw = np.arctan2(approach[1], approach[0]) + (0.0 if camera_up_for(approach, handle) else np.pi)
        place_quat = top_down_quat(yaw)
        to_base = np.array([*(ROBOT_BASE_POSITION[:2] - board[:2]), 0.0])
        middle = board + PLACE_SHIFT * to_base / np.linalg.norm(to_base)
        place = middle + HANDLE_CENTRE * approach + [0, 0, BOARD_HALF[2] + RELEASE_HEIGHT]
        return [
            keystep(handle - PRE_GRASP_DISTANCE * approach + [0, 0, PRE_GRASP_RISE], grasp_quat, gripper_open=True),
            keystep(handle, grasp_quat, gripper_open=False),
            keystep(lift, grasp_quat, gripper_open=False),
            keystep(place, place_quat, gripper_open=True),
        ]
