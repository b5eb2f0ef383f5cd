"""Take umbrella out of umbrella stand.

**Task description:** grasp the closed umbrella by its handle and lift it up and out of the stand. The umbrella
(tip down) is a shaft with a folded canopy (a convex cone) and a handle on top; the stand is an open tube of
``STAND_SEGMENTS`` convex wall boxes on a floor disc, fixed on the table.

**Instructions:** "take umbrella out of umbrella stand" / "grasping the umbrella by its handle, lift it up and
out of the stand" / "remove the umbrella from the stand" / "retrieve the umbrella from the stand" /
"get the umbrella" / "lift the umbrella out of the stand".

**Randomisations:** the stand (with the umbrella standing in it) is placed at a uniform spot of
``TASK_X`` x ``±TASK_SIDE`` (left or right of the resting hand) with a uniform z-rotation in ±pi; one
variation.

**Success conditions:** the umbrella's tip is more than ``OUT_CLEARANCE`` above the stand's rim (no grasp or
release condition).

**Keysteps (expert):** 1. above the handle (high enough that the straight approach clears the umbrella), open;
2. down around the handle, close; 3. lift straight up by ``LIFT_HEIGHT``.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from sugar_envs.actions import keystep
from sugar_envs.approach import open_fingers_clear
from sugar_envs.assets import yaw_pose
from sugar_envs.base_task import SugarTaskEnv
from sugar_envs.geometry import tool_yaw
from sugar_envs.registry import Variations, register_task
from sugar_envs.shapes import CYLINDER_UPRIGHT, add_disc, add_tube, cone_mesh_file, tube_mesh_file

STAND_INNER_RADIUS = 0.035
STAND_OUTER_RADIUS = 0.043
STAND_HEIGHT = 0.11
"""Height (m) of the stand's rim above the table."""
STAND_FLOOR = 0.01
STAND_SEGMENTS = 14
STAND_COLOUR = (0.25, 0.3, 0.35, 1.0)
SHAFT_RADIUS = 0.006
SHAFT_LENGTH = 0.22
"""Tip to handle (m); the umbrella's frame has its origin at the tip, z along the shaft."""
CANOPY_RADIUS = 0.024
CANOPY_TOP = 0.17
"""Height (m, umbrella frame) of the folded canopy's widest, upper end."""
CANOPY_LENGTH = 0.13
HANDLE_RADIUS = 0.012
HANDLE_LENGTH = 0.07
CANOPY_COLOUR = (0.1, 0.15, 0.6, 1.0)
HANDLE_COLOUR = (0.15, 0.08, 0.03, 1.0)
SHAFT_COLOUR = (0.7, 0.7, 0.7, 1.0)
CANOPY_DENSITY = 300.0
"""kg/m^3: folded fabric around the ribs; the umbrella weighs about 60 g."""
HANDLE_DENSITY = 600.0
HANDLE_FRICTION = 1.0
TASK_X = (-0.12, 0.06)
"""Range (m) of the stand's x."""
TASK_SIDE = (0.13, 0.2)
"""Range (m) of the stand's distance to the left or right of the resting hand (y = 0): the tall umbrella
would stand in the way of the resting hand and forearm in front of or behind it, and the tool reaches a
pre-grasp high above it straight sideways with its fingers spanning across the way."""
GRASP_DEPTH = 0.03
"""How far (m) below the handle's top end the tool centre goes."""
PRE_GRASP_HEIGHTS = np.arange(0.06, 0.301, 0.02)
"""Candidate heights (m) of the pre-grasp above the grasp pose; the expert takes the lowest whose straight
approach from the rest pose passes above the umbrella."""
APPROACH_CLEARANCE = 0.02
"""Margin (m) the approach keeps from the umbrella, above and sideways."""
LIFT_HEIGHT = 0.17
"""Lift (m): the stand's height plus a margin, so the tip clears the rim."""
OUT_CLEARANCE = 0.02
"""Success once the tip is this far (m) above the rim."""


@register_task(
    "SugarTakeUmbrella-v0",
    keystep_limit=3,
    variations=Variations.single(),
    instructions=("take umbrella out of umbrella stand",
                  "grasping the umbrella by its handle, lift it up and out of the stand",
                  "remove the umbrella from the stand", "retrieve the umbrella from the stand", "get the umbrella",
                  "lift the umbrella out of the stand"),
)
class TakeUmbrella(SugarTaskEnv):
    def build_objects(self) -> None:
        builder = self.scene.create_actor_builder()
        stand_colour = sapien.render.RenderMaterial(base_color=list(STAND_COLOUR))
        add_tube(builder, STAND_INNER_RADIUS, STAND_OUTER_RADIUS, STAND_HEIGHT, segments=STAND_SEGMENTS)
        builder.add_visual_from_file(str(tube_mesh_file(STAND_INNER_RADIUS, STAND_OUTER_RADIUS, STAND_HEIGHT)),
                                     material=stand_colour)
        add_disc(builder, STAND_INNER_RADIUS, STAND_FLOOR, material=stand_colour)
        builder.initial_pose = sapien.Pose(p=[0, 0.4, 0])
        self.stand = builder.build_kinematic(name="umbrella_stand")

        builder = self.scene.create_actor_builder()
        shaft = sapien.Pose(p=[0, 0, SHAFT_LENGTH / 2], q=CYLINDER_UPRIGHT)
        builder.add_cylinder_collision(shaft, SHAFT_RADIUS, SHAFT_LENGTH / 2)
        builder.add_cylinder_visual(shaft, SHAFT_RADIUS, SHAFT_LENGTH / 2,
                                    material=sapien.render.RenderMaterial(base_color=list(SHAFT_COLOUR)))
        # the cone file has its base at z = 0 and apex up: flip it so the canopy tapers toward the tip
        canopy = sapien.Pose(p=[0, 0, CANOPY_TOP], q=euler2quat(np.pi, 0, 0))
        cone = str(cone_mesh_file(CANOPY_RADIUS, CANOPY_LENGTH))
        builder.add_convex_collision_from_file(cone, canopy, density=CANOPY_DENSITY)
        builder.add_visual_from_file(cone, canopy,
                                     material=sapien.render.RenderMaterial(base_color=list(CANOPY_COLOUR)))
        handle = sapien.Pose(p=[0, 0, SHAFT_LENGTH + HANDLE_LENGTH / 2], q=CYLINDER_UPRIGHT)
        builder.add_cylinder_collision(handle, HANDLE_RADIUS, HANDLE_LENGTH / 2, density=HANDLE_DENSITY,
                                       material=sapien.pysapien.physx.PhysxMaterial(HANDLE_FRICTION,
                                                                                    HANDLE_FRICTION, 0.0))
        builder.add_cylinder_visual(handle, HANDLE_RADIUS, HANDLE_LENGTH / 2,
                                    material=sapien.render.RenderMaterial(base_color=list(HANDLE_COLOUR)))
        builder.initial_pose = sapien.Pose(p=[0, 0.4, STAND_FLOOR])
        self.umbrella = builder.build(name="umbrella")

    def place_objects(self) -> None:
        centre = np.array([self.rng.uniform(*TASK_X), self.rng.choice([-1, 1]) * self.rng.uniform(*TASK_SIDE)])
        yaw = self.rng.uniform(-np.pi, np.pi)
        self.stand.set_pose(yaw_pose([*centre, 0.0], yaw))
        self.umbrella.set_pose(yaw_pose([*centre, STAND_FLOOR], yaw))
        self.umbrella.set_linear_velocity(torch.zeros(1, 3))
        self.umbrella.set_angular_velocity(torch.zeros(1, 3))

    def evaluate(self) -> dict:
        # the umbrella's origin is its tip
        tip_height = self.umbrella.pose.p[:, 2]
        return {"success": tip_height > STAND_HEIGHT + OUT_CLEARANCE, "tip_height": tip_height}

    def expert_keysteps(self) -> list[np.ndarray]:
        pose = self.umbrella.pose.sp
        top = (pose * sapien.Pose(p=[0, 0, SHAFT_LENGTH + HANDLE_LENGTH])).p.astype(float)
        grasp = top - [0.0, 0.0, GRASP_DEPTH]
        # the rest orientation throughout (the handle is round): a straight screw motion, fingers spanning x
        tool, quat = self.tcp_position(), self.agent.tcp.pose.q[0].cpu().numpy().astype(float)
        yaw = tool_yaw(quat)
        up = np.array([0.0, 0.0, 1.0])
        height = next((h for h in PRE_GRASP_HEIGHTS
                       if open_fingers_clear(tool, yaw, grasp + h * up, yaw, top, CANOPY_RADIUS, top[2],
                                             APPROACH_CLEARANCE)),
                      PRE_GRASP_HEIGHTS[-1])
        return [
            keystep(grasp + height * up, quat, gripper_open=True),
            keystep(grasp, quat, gripper_open=False),
            keystep(grasp + LIFT_HEIGHT * up, quat, gripper_open=False),
        ]
