"""Pick up cup.

**Task description:** grasp the cup of the named colour by its rim and lift it; a cup of another colour is a
distractor. Cups are hollow and open at the top: a wall of ``CUP_WALL_SEGMENTS`` convex boxes on a disc bottom.

**Instructions:** "pick up the {c} cup" / "grasp the {c} cup and lift it" / "lift the {c} cup".

**Randomisations:** the task (both cups) is placed at a uniform spot of ``TASK_LOW``..``TASK_HIGH`` with a
uniform z-rotation in ±pi; in the task frame the two cups stand ``CUP_SPACING`` (>= 10 cm) apart with a uniform
spin each; target colour = ``COLOURS[variation]``, distractor a random other colour.

**Success conditions:** the target cup is grasped AND its bottom is more than ``LIFT_CLEARANCE`` above the
table (lifted clear of where it stood).

**Keysteps (expert):** 1. above the rim, on the side nearest the robot that faces away from the distractor,
open; 2. down around the wall, close; 3. lift straight up by ``LIFT_HEIGHT``.
"""

from __future__ import annotations

import numpy as np
import sapien

from sugar_envs.actions import keystep
from sugar_envs.assets import yaw_pose
from sugar_envs.base_task import SugarTaskEnv, set_actor_colour
from sugar_envs.colors import COLOURS
from sugar_envs.geometry import ROBOT_BASE_POSITION, heading, tool_yaw, top_down_quat, wrap_half_turn
from sugar_envs.registry import Variations, register_task
from sugar_envs.sampling import other_colour_indices
from sugar_envs.shapes import add_disc, add_tube, tube_mesh_file

CUP_OUTER_RADIUS = 0.035
"""Cup outer radius (m): a 7 cm mug-sized cup."""
CUP_WALL = 0.005
"""Wall thickness (m)."""
CUP_HEIGHT = 0.09
CUP_BOTTOM = 0.008
"""Thickness of the cup's bottom disc (m)."""
CUP_WALL_SEGMENTS = 16
CUP_DENSITY = 700.0
"""kg/m^3 (plastic-like): about 110 g per cup."""
CUP_FRICTION = 1.0
CUP_SPACING = 0.14
"""Distance (m) between the two cup centres (the task asks for at least 10 cm, docs/tasks.md)."""
TASK_LOW = (-0.12, -0.15)
TASK_HIGH = (0.08, 0.15)
"""Workspace box (m) of the task centre (the midpoint between the cups)."""
GRASP_DEPTH = 0.025
"""How far (m) below the rim the tool centre goes: the finger pads hold the top of the wall."""
GRASP_SIDES = 16
"""Candidate wall points (evenly spaced directions around the cup) for the expert's grasp."""
PRE_GRASP_HEIGHT = 0.08
"""Height (m) of the pre-grasp above the grasp pose."""
LIFT_HEIGHT = 0.12
LIFT_CLEARANCE = 0.03
"""The cup counts as lifted once its bottom is this far (m) above the table."""


@register_task(
    "SugarPickUpCup-v0",
    keystep_limit=3,
    variations=Variations.colours(COLOURS),
    instructions=("pick up the {c} cup", "grasp the {c} cup and lift it", "lift the {c} cup"),
)
class PickUpCup(SugarTaskEnv):
    def build_objects(self) -> None:
        friction = sapien.pysapien.physx.PhysxMaterial(CUP_FRICTION, CUP_FRICTION, 0.0)
        self.cups = []
        for index in range(2):
            builder = self.scene.create_actor_builder()
            colour = sapien.render.RenderMaterial(base_color=[1, 1, 1, 1])
            add_tube(builder, CUP_OUTER_RADIUS - CUP_WALL, CUP_OUTER_RADIUS, CUP_HEIGHT,
                     segments=CUP_WALL_SEGMENTS, physical_material=friction, density=CUP_DENSITY)
            builder.add_visual_from_file(str(tube_mesh_file(CUP_OUTER_RADIUS - CUP_WALL, CUP_OUTER_RADIUS,
                                                            CUP_HEIGHT)), material=colour)
            add_disc(builder, CUP_OUTER_RADIUS - CUP_WALL / 2, CUP_BOTTOM, material=colour,
                     physical_material=friction, density=CUP_DENSITY)
            builder.initial_pose = sapien.Pose(p=[0.2 * index, 0.3, 0])
            self.cups.append(builder.build(name=f"cup_{index}"))

    def place_objects(self) -> None:
        centre = self.rng.uniform(TASK_LOW, TASK_HIGH)
        yaw = self.rng.uniform(-np.pi, np.pi)
        offset = CUP_SPACING / 2 * heading(yaw)
        colours = [self.variation, *other_colour_indices(self.rng, self.variation, 1)]
        for cup, side, colour in zip(self.cups, (1, -1), colours, strict=True):
            spin = self.rng.uniform(-np.pi, np.pi)
            cup.set_pose(yaw_pose([*(centre + side * offset), 0.0], spin))
            set_actor_colour(cup, COLOURS[colour].rgb)

    @property
    def target(self):
        return self.cups[0]

    def evaluate(self) -> dict:
        grasped = self.agent.is_grasping(self.target)
        lifted = self.target.pose.p[:, 2] > LIFT_CLEARANCE
        return {"success": grasped & lifted, "grasped": grasped, "lifted": lifted}

    def expert_keysteps(self) -> list[np.ndarray]:
        cup = self.actor_position(self.target)
        side = self._grasp_side(cup, self.actor_position(self.cups[1]))
        rim = cup + np.array([*(side * (CUP_OUTER_RADIUS - CUP_WALL / 2)), CUP_HEIGHT - GRASP_DEPTH])
        # fingers close along the tool's y axis: turn it radial so the pads squeeze the wall, by the smaller of
        # the two turns that do (the gripper is symmetric)
        yaw = tool_yaw(self.agent.tcp.pose.q[0].cpu().numpy())
        quat = top_down_quat(yaw + wrap_half_turn(np.arctan2(side[1], side[0]) - np.pi / 2 - yaw))
        up = np.array([0.0, 0.0, 1.0])
        return [
            keystep(rim + PRE_GRASP_HEIGHT * up, quat, gripper_open=True),
            keystep(rim, quat, gripper_open=False),
            keystep(rim + LIFT_HEIGHT * up, quat, gripper_open=False),
        ]

    def _grasp_side(self, cup: np.ndarray, distractor: np.ndarray) -> np.ndarray:
        """Unit xy direction from the cup's centre to the wall point to grasp: facing at least a right angle away
        from the distractor (the outer finger then stays clear of it), and of those the nearest to the robot's
        base (the arm reaches it most easily)."""
        angles = np.linspace(-np.pi, np.pi, GRASP_SIDES, endpoint=False)
        sides = heading(angles)
        towards_distractor = (distractor - cup)[:2]
        sides = sides[sides @ towards_distractor <= 0]
        distance_to_base = np.linalg.norm(cup[:2] + CUP_OUTER_RADIUS * sides - ROBOT_BASE_POSITION[:2], axis=1)
        return sides[np.argmin(distance_to_base)]
