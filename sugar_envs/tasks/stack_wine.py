"""Stack wine.

**Task description:** a wine bottle (body, shoulder and neck) stands on the table next to a wooden wine rack,
a block with an open-topped square slot; put the bottle into the slot, standing upright.

**Instructions:** "stack wine bottle" / "slide the bottle onto the wine rack" / "put the wine away" /
"leave the wine on the shelf" / "grasp the bottle and put it away" / "place the wine bottle on the wine rack".

**Randomisations:** the task (rack and bottle together) is placed at a uniform spot of ``TASK_LOW``..``TASK_HIGH``
with a uniform z-rotation in +-``TASK_ROTATION``; the bottle stands ``BOTTLE_OFFSET`` from the rack in the task
frame, jittered by up to ``BOTTLE_JITTER`` per axis.

**Success conditions:** the bottle stands in the slot: its axis within ``SLOT_TOLERANCE`` of the slot centre,
its bottom less than ``SEATED_HEIGHT`` above the slot floor, and tilted less than ``MAX_TILT`` (no release
condition).

**Keysteps (expert):** 1. above the neck, open; 2. at the neck, close; 3. lift the bottle clear of the rack
walls; 4. above the slot; 5. lower into the slot, release.
"""

from __future__ import annotations

import numpy as np
import torch

from sugar_envs.actions import keystep
from sugar_envs.assets import add_box, add_vertical_cylinder, grip_material, new_builder, yaw_pose
from sugar_envs.base_task import SugarTaskEnv
from sugar_envs.geometry import rotate_z, top_down_quat, wrap_half_turn
from sugar_envs.registry import Variations, register_task

BODY_RADIUS = 0.032
BODY_HEIGHT = 0.15
SHOULDER_RADIUS = 0.022
SHOULDER_HEIGHT = 0.02
NECK_RADIUS = 0.013
NECK_HEIGHT = 0.07
BOTTLE_DENSITY = 400.0
"""kg/m^3 of the solid bottle model (about 0.2 kg in all, like a glass bottle with some wine)."""
NECK_GRASP_HEIGHT = BODY_HEIGHT + SHOULDER_HEIGHT + 0.045
"""Height (m) above the bottle bottom where the fingers close on the neck."""

SLOT_HALF_WIDTH = 0.0425
"""Half the inner width (m) of the square slot: 1 cm of clearance around the bottle body."""
RACK_WALL = 0.02
RACK_BASE_HEIGHT = 0.02
"""Thickness (m) of the rack's base plate; its top is the slot floor."""
RACK_WALL_HEIGHT = 0.07

TASK_LOW = (-0.17, -0.08)
TASK_HIGH = (-0.02, 0.08)
TASK_ROTATION = np.pi / 4
BOTTLE_OFFSET = np.array([0.0, -0.22])
"""Bottle position relative to the rack in the task frame (m)."""
BOTTLE_JITTER = 0.02

SLOT_TOLERANCE = 0.025
"""Largest horizontal distance (m) of the bottle axis from the slot centre that counts as in the slot."""
SEATED_HEIGHT = 0.02
"""Largest height (m) of the bottle bottom above the slot floor that counts as seated."""
MAX_TILT = np.deg2rad(20)

PRE_GRASP_HEIGHT = 0.1
CARRY_CLEARANCE = 0.05
"""Height (m) of the bottle bottom above the rack walls while it is carried."""
RELEASE_HEIGHT = 0.005
"""Height (m) of the bottle bottom above the slot floor when the gripper opens."""


@register_task(
    "SugarStackWine-v0",
    keystep_limit=6,
    variations=Variations.single(),
    instructions=("stack wine bottle", "slide the bottle onto the wine rack", "put the wine away",
                  "leave the wine on the shelf", "grasp the bottle and put it away",
                  "place the wine bottle on the wine rack"),
)
class StackWine(SugarTaskEnv):
    def build_objects(self) -> None:
        self.bottle = self._build_bottle()
        self.rack = self._build_rack()

    def _build_bottle(self):
        builder = new_builder(self.scene, (0, 0.3, 0))
        glass, material = (0.08, 0.3, 0.12), grip_material()
        add_vertical_cylinder(builder, BODY_RADIUS, BODY_HEIGHT / 2, (0, 0, BODY_HEIGHT / 2), glass,
                              BOTTLE_DENSITY, material)
        add_vertical_cylinder(builder, SHOULDER_RADIUS, SHOULDER_HEIGHT / 2,
                              (0, 0, BODY_HEIGHT + SHOULDER_HEIGHT / 2), glass, BOTTLE_DENSITY, material)
        add_vertical_cylinder(builder, NECK_RADIUS, NECK_HEIGHT / 2,
                              (0, 0, BODY_HEIGHT + SHOULDER_HEIGHT + NECK_HEIGHT / 2), glass, BOTTLE_DENSITY,
                              material)
        # a paper label and a red capsule, visual only
        add_vertical_cylinder(builder, BODY_RADIUS + 0.001, 0.03, (0, 0, 0.08), (0.92, 0.88, 0.75), collision=False)
        top = BODY_HEIGHT + SHOULDER_HEIGHT + NECK_HEIGHT
        add_vertical_cylinder(builder, NECK_RADIUS + 0.001, 0.012, (0, 0, top - 0.012), (0.6, 0.05, 0.1),
                              collision=False)
        return builder.build(name="wine_bottle")

    def _build_rack(self):
        builder = new_builder(self.scene, (0, -0.3, 0))
        wood = (0.55, 0.35, 0.18)
        outer = SLOT_HALF_WIDTH + RACK_WALL
        add_box(builder, (outer, outer, RACK_BASE_HEIGHT / 2), (0, 0, RACK_BASE_HEIGHT / 2), wood)
        wall_z = RACK_BASE_HEIGHT + RACK_WALL_HEIGHT / 2
        for sign in (-1, 1):
            add_box(builder, (RACK_WALL / 2, outer, RACK_WALL_HEIGHT / 2),
                    (sign * (SLOT_HALF_WIDTH + RACK_WALL / 2), 0, wall_z), wood)
            add_box(builder, (SLOT_HALF_WIDTH, RACK_WALL / 2, RACK_WALL_HEIGHT / 2),
                    (0, sign * (SLOT_HALF_WIDTH + RACK_WALL / 2), wall_z), wood)
        return builder.build_kinematic(name="wine_rack")

    def place_objects(self) -> None:
        origin = self.rng.uniform(TASK_LOW, TASK_HIGH)
        self.task_yaw = self.rng.uniform(-TASK_ROTATION, TASK_ROTATION)
        offset = BOTTLE_OFFSET + self.rng.uniform(-BOTTLE_JITTER, BOTTLE_JITTER, size=2)
        self.rack.set_pose(yaw_pose([*origin, 0.0], self.task_yaw))
        bottle_xy = origin + rotate_z(offset, self.task_yaw)
        self.bottle.set_pose(yaw_pose([*bottle_xy, 0.0], self.rng.uniform(-np.pi, np.pi)))

    def evaluate(self) -> dict:
        offset = self.bottle.pose.p - self.rack.pose.p
        centred = torch.linalg.norm(offset[:, :2], dim=1) < SLOT_TOLERANCE
        seated = offset[:, 2] - RACK_BASE_HEIGHT < SEATED_HEIGHT
        # the bottle's z axis in the world: third column of its rotation, from the w x y z quaternion
        w, x, y, z = self.bottle.pose.q.unbind(1)
        upright = 1 - 2 * (x * x + y * y) > np.cos(MAX_TILT)
        return {"success": centred & seated & upright, "centred": centred, "seated": seated, "upright": upright}

    def expert_keysteps(self) -> list[np.ndarray]:
        bottle = self.actor_position(self.bottle)
        slot = self.actor_position(self.rack)
        quat = top_down_quat(wrap_half_turn(self.task_yaw))
        neck = bottle + [0, 0, NECK_GRASP_HEIGHT]
        carry_z = RACK_BASE_HEIGHT + RACK_WALL_HEIGHT + CARRY_CLEARANCE + NECK_GRASP_HEIGHT
        release_z = RACK_BASE_HEIGHT + RELEASE_HEIGHT + NECK_GRASP_HEIGHT
        return [
            keystep(neck + [0, 0, PRE_GRASP_HEIGHT], quat, gripper_open=True),
            keystep(neck, quat, gripper_open=False),
            keystep([neck[0], neck[1], carry_z], quat, gripper_open=False),
            keystep([slot[0], slot[1], carry_z], quat, gripper_open=False),
            keystep([slot[0], slot[1], release_z], quat, gripper_open=True),
        ]

