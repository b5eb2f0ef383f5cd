"""Put money in safe.

**Task description:** a stack of bank notes lies on the table in front of an open safe with three shelves (door
fixed open); put the notes on the named shelf.

**Instructions:** "put the money away in the safe on the {s} shelf" / "leave the money on the {s} shelf on the
safe" / "place the stack of bank notes on the {s} shelf of the safe", with {s} = bottom, middle, top.

**Randomisations:** the safe's front is placed at a uniform spot of ``TASK_LOW``..``TASK_HIGH``, the task
z-rotation is uniform in [0, pi/2] (the opening faces ``FACING_AT_ZERO`` at 0: it turns from 45 deg left
to 45 deg right of facing the robot); the notes lie ``NOTE_DISTANCE`` in front
of the opening, ``NOTE_LATERAL`` to the side, their long axis along the safe's normal turned by up to
``NOTE_YAW``; variation = shelf (0 bottom, 1 middle, 2 top).

**Success conditions:** the notes lie flat on the chosen shelf with their centre inside the safe
(``_safe.on_shelf``), AND they are not grasped.

**Keysteps (expert):** 1. above the outer end of the notes, pointing down, open; 2. at it, close; 3. lift (up
to the shelf's height or ``MAX_LIFT``); 4. in front of the shelf, the notes pointing into it; 5. slide them in
(the hand stays outside), release.
"""

from __future__ import annotations

import numpy as np

from sugar_envs.actions import keystep
from sugar_envs.assets import yaw_pose
from sugar_envs.base_task import SugarTaskEnv
from sugar_envs.geometry import rotate_z, top_down_quat
from sugar_envs.registry import register_task
from sugar_envs.tasks._safe import (
    NOTE_HALF,
    SHELF_TOPS,
    SHELF_VARIATIONS,
    build_notes,
    build_safe,
    on_shelf,
    place_safe,
    safe_to_world,
    world_to_safe,
)

FACING_AT_ZERO = 3 * np.pi / 4
"""Direction (rad, world) the opening faces at task rotation 0: 45 deg left of facing the robot."""
TASK_LOW = (0.1, -0.08)
TASK_HIGH = (0.15, 0.08)
NOTE_DISTANCE = (0.2, 0.26)
"""Range (m) of the notes' centre distance in front of the opening."""
NOTE_LATERAL = 0.05
NOTE_YAW = 0.15

GRASP_FROM_END = 0.016
"""Distance (m) from the notes' outer end to the fingers' centre (the finger pads are 2.2 cm wide)."""
GRASP_HEIGHT = 0.012
"""Tool height (m) above the notes' bottom face when pinching them (fingertips 2 mm above the bottom)."""
PRE_GRASP_HEIGHT = 0.1
MAX_LIFT = 0.15
"""Highest tool height (m) of the straight lift; the move to the shelf climbs the rest of the way."""
SHELF_GAP = 0.012
"""Height (m) of the held notes' bottom above the shelf while sliding them in."""
ENTRY_GAP = 0.02
"""Distance (m) of the notes' inner end in front of the opening at the keystep before sliding in."""
HAND_CLEARANCE = 0.048
"""Distance (m) of the tool in front of the opening at release: the hand (3.2 cm to its side, 4.4 cm at the
flange) stays outside; the wrist camera (5.8 cm) passes below the front edge of the shelf above."""


@register_task(
    "SugarPutMoney-v0",
    keystep_limit=5,
    variations=SHELF_VARIATIONS,
    instructions=("put the money away in the safe on the {s} shelf", "leave the money on the {s} shelf on the safe",
                  "place the stack of bank notes on the {s} shelf of the safe"),
)
class PutMoney(SugarTaskEnv):
    def build_objects(self) -> None:
        self.safe = build_safe(self.scene)
        self.notes = build_notes(self.scene, "bank_notes")

    def place_objects(self) -> None:
        self.origin = self.rng.uniform(TASK_LOW, TASK_HIGH)
        # safe frame x = the opening's outward normal
        self.safe_yaw = FACING_AT_ZERO + self.rng.uniform(0.0, np.pi / 2)
        place_safe(self.safe, self.origin, self.safe_yaw)
        local = [self.rng.uniform(*NOTE_DISTANCE), self.rng.uniform(-NOTE_LATERAL, NOTE_LATERAL), NOTE_HALF[2]]
        self.note_yaw = self.safe_yaw + self.rng.uniform(-NOTE_YAW, NOTE_YAW)
        self.notes.set_pose(yaw_pose(safe_to_world(self.origin, self.safe_yaw, local), self.note_yaw))

    def evaluate(self) -> dict:
        placed = on_shelf(world_to_safe(self.safe, self.notes.pose.p), self.variation)
        released = ~self.agent.is_grasping(self.notes)
        return {"success": placed & released, "on_shelf": placed, "released": released}

    def expert_keysteps(self) -> list[np.ndarray]:
        notes = self.actor_position(self.notes)
        outward = rotate_z([1.0, 0.0, 0.0], self.note_yaw)
        grasp = notes + (NOTE_HALF[0] - GRASP_FROM_END) * outward + [0, 0, GRASP_HEIGHT - NOTE_HALF[2]]
        # the wrist camera (the tool's +x side) faces the safe: the yaw the arm reaches from rest
        grasp_quat = top_down_quat(self.note_yaw - np.pi)
        insert_quat = top_down_quat(self.safe_yaw - np.pi)
        carry_z = SHELF_TOPS[self.variation] + SHELF_GAP + GRASP_HEIGHT
        held_length = 2 * NOTE_HALF[0] - GRASP_FROM_END
        entry = safe_to_world(self.origin, self.safe_yaw, [held_length + ENTRY_GAP, 0.0, carry_z])
        inside = safe_to_world(self.origin, self.safe_yaw, [HAND_CLEARANCE, 0.0, carry_z])
        return [
            keystep(grasp + [0, 0, PRE_GRASP_HEIGHT], grasp_quat, gripper_open=True),
            keystep(grasp, grasp_quat, gripper_open=False),
            keystep([grasp[0], grasp[1], min(carry_z, MAX_LIFT)], grasp_quat, gripper_open=False),
            keystep(entry, insert_quat, gripper_open=False),
            keystep(inside, insert_quat, gripper_open=True),
        ]
