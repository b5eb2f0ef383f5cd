"""Push button.

**Task description:** press the button down with the closed gripper. The button is an articulation: a hollow
housing (coloured base) fixed to the table and a plunger on a vertical prismatic joint, held up by a spring
(a joint drive of stiffness ``SPRING_STIFFNESS`` toward the rest position) so it returns when released. The
plunger's cap is red and turns green while the plunger is pressed past ``PRESS_THRESHOLD``.

**Instructions:** "push the {c} button" / "push down the {c} button" / "press the button with the {c} base" /
"press the {c} button" ({c} = the base colour).

**Randomisations:** the button is placed at a uniform spot of ``TASK_LOW``..``TASK_HIGH`` with a uniform
z-rotation in ±pi; base colour = ``BUTTON_COLOURS[variation]`` (RLBench's colour table without red and lime).

**Success conditions:** the plunger's joint travel exceeds ``PRESS_THRESHOLD`` (3 mm).

**Keysteps (expert):** 1. ``PRE_PRESS_HEIGHT`` above the cap, closing the gripper; 2. down to ``PRESS_DEPTH``
below the cap's rest height, gripper closed.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from sugar_envs.actions import keystep
from sugar_envs.assets import yaw_pose
from sugar_envs.base_task import SugarTaskEnv
from sugar_envs.colors import COLOURS
from sugar_envs.geometry import tool_yaw, top_down_quat, wrap_quarter_turn
from sugar_envs.registry import Variations, register_task
from sugar_envs.shapes import CYLINDER_UPRIGHT

BUTTON_COLOURS = tuple(colour for colour in COLOURS if colour.name not in ("red", "lime"))
"""The 18 base colours: red and lime would be confused with the cap's states."""
HOUSING_HALF = 0.04
"""Half side (m) of the square housing."""
HOUSING_HEIGHT = 0.03
HOUSING_FLOOR = 0.005
HOLE_HALF = 0.022
"""Half side (m) of the square hole the plunger moves in."""
PLUNGER_RADIUS = 0.018
PLUNGER_LENGTH = 0.025
PLUNGER_PROTRUSION = 0.015
"""How far (m) the plunger's top stands above the housing at rest."""
CAP_THICKNESS = 0.004
"""The red / green cap on top of the plunger (visual only, part of the plunger's top)."""
PLUNGER_TRAVEL = 0.012
"""Joint limit (m): the plunger bottoms out before it reaches the housing floor."""
PLUNGER_DENSITY = 500.0
SPRING_STIFFNESS = 300.0
"""N/m: holds the ~13 g plunger up (0.1 N sag < 1 mm) and resists the Panda with ~3 N at 1 cm."""
SPRING_DAMPING = 5.0
PRESS_THRESHOLD = 0.003
"""Joint travel (m) that counts as pressed (success; the cap turns green)."""
TASK_LOW = (-0.15, -0.2)
TASK_HIGH = (0.15, 0.2)
PRE_PRESS_HEIGHT = 0.06
"""Height (m) of the first keystep above the cap."""
PRESS_DEPTH = 0.01
"""How far (m) below the cap's rest height the expert sends the tool (beyond the threshold, within travel)."""
CAP_RED = (1.0, 0.0, 0.0, 1.0)
CAP_GREEN = (0.0, 1.0, 0.0, 1.0)


@register_task(
    "SugarPushButton-v0",
    keystep_limit=2,
    variations=Variations.colours(BUTTON_COLOURS),
    instructions=("push the {c} button", "push down the {c} button", "press the button with the {c} base",
                  "press the {c} button"),
)
class PushButton(SugarTaskEnv):
    def build_objects(self) -> None:
        builder = self.scene.create_articulation_builder()
        self.base_material = sapien.render.RenderMaterial(base_color=[1, 1, 1, 1])
        housing = builder.create_link_builder()
        housing.set_name("housing")
        wall_half = (HOUSING_HALF - HOLE_HALF) / 2
        height_half = HOUSING_HEIGHT / 2
        for side in (-1, 1):  # four walls around the hole, plus the floor
            for half, centre in (([wall_half, HOUSING_HALF, height_half], [side * (HOLE_HALF + wall_half), 0]),
                                 ([HOLE_HALF, wall_half, height_half], [0, side * (HOLE_HALF + wall_half)])):
                pose = sapien.Pose(p=[*centre, height_half])
                housing.add_box_collision(pose, half)
                housing.add_box_visual(pose, half, material=self.base_material)
        floor = sapien.Pose(p=[0, 0, HOUSING_FLOOR / 2])
        housing.add_box_collision(floor, [HOLE_HALF, HOLE_HALF, HOUSING_FLOOR / 2])
        housing.add_box_visual(floor, [HOLE_HALF, HOLE_HALF, HOUSING_FLOOR / 2], material=self.base_material)

        plunger = builder.create_link_builder(housing)
        plunger.set_name("plunger")
        top = HOUSING_HEIGHT + PLUNGER_PROTRUSION
        # joint frame with its x axis up: positive joint position lifts the plunger, pressing makes it negative
        plunger.set_joint_name("plunger_joint")
        plunger.set_joint_properties("prismatic", limits=[[-PLUNGER_TRAVEL, 0.0]],
                                     pose_in_parent=sapien.Pose(p=[0, 0, top], q=CYLINDER_UPRIGHT),
                                     pose_in_child=sapien.Pose(q=CYLINDER_UPRIGHT), friction=0.0, damping=0.0)
        stem = sapien.Pose(p=[0, 0, -PLUNGER_LENGTH / 2], q=CYLINDER_UPRIGHT)
        plunger.add_cylinder_collision(stem, PLUNGER_RADIUS, PLUNGER_LENGTH / 2, density=PLUNGER_DENSITY)
        stem_half = (PLUNGER_LENGTH - CAP_THICKNESS) / 2
        plunger.add_cylinder_visual(sapien.Pose(p=[0, 0, -CAP_THICKNESS - stem_half], q=CYLINDER_UPRIGHT),
                                    PLUNGER_RADIUS, stem_half,
                                    material=sapien.render.RenderMaterial(base_color=[0.85, 0.85, 0.85, 1]))
        plunger.add_cylinder_visual(sapien.Pose(p=[0, 0, -CAP_THICKNESS / 2], q=CYLINDER_UPRIGHT),
                                    PLUNGER_RADIUS, CAP_THICKNESS / 2,
                                    material=sapien.render.RenderMaterial(base_color=list(CAP_RED)))
        builder.initial_pose = sapien.Pose(p=[0, 0.3, 0])
        self.button = builder.build(name="button", fix_root_link=True)
        self.plunger_joint = self.button.active_joints[0]
        self.plunger_joint.set_drive_properties(SPRING_STIFFNESS, SPRING_DAMPING)
        self.plunger_joint.set_drive_target(0.0)
        self._cap_pressed = False

    def place_objects(self) -> None:
        centre = self.rng.uniform(TASK_LOW, TASK_HIGH)
        self.yaw = self.rng.uniform(-np.pi, np.pi)
        self.button.set_pose(yaw_pose([*centre, 0.0], self.yaw))
        self.button.set_qpos(torch.zeros(1, 1))
        self.button.set_qvel(torch.zeros(1, 1))
        self.base_material.set_base_color([*BUTTON_COLOURS[self.variation].rgb, 1.0])
        self._show_pressed(False)

    def travel(self) -> torch.Tensor:
        """How far (m) the plunger is pushed in, per scene."""
        return -self.button.get_qpos()[:, 0]

    def _show_pressed(self, pressed: bool) -> None:
        """Colour the cap green while pressed past the threshold, red otherwise (only on a change: cheap)."""
        if pressed == self._cap_pressed:
            return
        self._cap_pressed = pressed
        body = self.plunger._objs[0].entity.find_component_by_type(sapien.render.RenderBodyComponent)
        cap = body.render_shapes[-1]
        for part in cap.parts if hasattr(cap, "parts") else [cap]:
            part.material.set_base_color(list(CAP_GREEN if pressed else CAP_RED))

    @property
    def plunger(self):
        return self.button.links_map["plunger"]

    def _after_control_step(self):
        super()._after_control_step()
        self._show_pressed(bool(self.travel()[0] > PRESS_THRESHOLD))

    def evaluate(self) -> dict:
        travel = self.travel()
        return {"success": travel > PRESS_THRESHOLD, "travel": travel}

    def expert_keysteps(self) -> list[np.ndarray]:
        cap = self.plunger.pose.p[0].cpu().numpy().astype(float)
        # closed fingers square to the housing, turned as little as possible (both outlines are about square)
        yaw = tool_yaw(self.agent.tcp.pose.q[0].cpu().numpy())
        quat = top_down_quat(yaw + wrap_quarter_turn(self.yaw - yaw))
        return [
            keystep(cap + [0, 0, PRE_PRESS_HEIGHT], quat, gripper_open=False),
            keystep(cap - [0, 0, PRESS_DEPTH], quat, gripper_open=False),
        ]
