"""Pick and lift.

**Task description:** grasp the cube of the named colour and lift it into the success zone, a visual-only
sphere floating above the table; two cubes of other colours are distractors.

**Instructions:** "pick up the {c} block and lift it up to the target" / "grasp the {c} block to the target" /
"lift the {c} block up to the target".

**Randomisations:** the three cubes are placed uniformly in ``SPAWN_LOW``..``SPAWN_HIGH`` on the table, at least
``MIN_SEPARATION`` apart, each with a uniform z-rotation; the zone centre is uniform in ``ZONE_LOW``..``ZONE_HIGH``;
target colour = ``COLOURS[variation]``, distractors two other distinct colours.

**Success conditions:** the target cube is grasped AND its centre is within ``ZONE_RADIUS`` of the zone centre.

**Keysteps (expert):** 1. above the cube, open; 2. at the cube, close; 3. lift straight up; 4. into the zone.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from transforms3d.euler import quat2euler

from sugar_envs.actions import keystep
from sugar_envs.assets import yaw_pose
from sugar_envs.base_task import SugarTaskEnv, set_actor_colour
from sugar_envs.colors import COLOURS
from sugar_envs.geometry import top_down_quat, wrap_quarter_turn
from sugar_envs.registry import Variations, register_task
from sugar_envs.sampling import other_colour_indices, sample_separated

CUBE_HALF_SIZE = 0.02
SPAWN_LOW = (-0.15, -0.2)
SPAWN_HIGH = (0.15, 0.2)
MIN_SEPARATION = 0.1
ZONE_RADIUS = 0.05
"""Success-zone sphere radius (m)."""
ZONE_LOW = (-0.1, -0.2, 0.18)
ZONE_HIGH = (0.1, 0.2, 0.3)
PRE_GRASP_HEIGHT = 0.1
"""Height (m) above the cube centre of the pre-grasp keystep."""
LIFT_HEIGHT = 0.12


@register_task(
    "SugarPickLift-v0",
    keystep_limit=4,
    variations=Variations.colours(COLOURS),
    instructions=("pick up the {c} block and lift it up to the target", "grasp the {c} block to the target",
                  "lift the {c} block up to the target"),
)
class PickLift(SugarTaskEnv):
    def build_objects(self) -> None:
        self.cubes = [
            actors.build_cube(self.scene, CUBE_HALF_SIZE, color=[1, 1, 1, 1], name=f"cube_{i}",
                              initial_pose=sapien.Pose(p=[0.1 * i, 0, CUBE_HALF_SIZE]))
            for i in range(3)
        ]
        self.zone = actors.build_sphere(self.scene, ZONE_RADIUS, color=[0.2, 0.9, 0.2, 1], name="success_zone",
                                        body_type="kinematic", add_collision=False,
                                        initial_pose=sapien.Pose(p=[0, 0, 0.25]))

    def place_objects(self) -> None:
        xy = sample_separated(self.rng, 3, SPAWN_LOW, SPAWN_HIGH, MIN_SEPARATION)
        colours = [self.variation, *other_colour_indices(self.rng, self.variation, 2)]
        for cube, position, colour in zip(self.cubes, xy, colours, strict=True):
            yaw = self.rng.uniform(-np.pi, np.pi)
            cube.set_pose(yaw_pose([*position, CUBE_HALF_SIZE], yaw))
            set_actor_colour(cube, COLOURS[colour].rgb)
        self.zone.set_pose(sapien.Pose(p=self.rng.uniform(ZONE_LOW, ZONE_HIGH)))

    @property
    def target(self):
        return self.cubes[0]

    def evaluate(self) -> dict:
        grasped = self.agent.is_grasping(self.target)
        in_zone = torch.linalg.norm(self.target.pose.p - self.zone.pose.p, dim=1) < ZONE_RADIUS
        return {"success": grasped & in_zone, "grasped": grasped, "in_zone": in_zone}

    def expert_keysteps(self) -> list[np.ndarray]:
        cube = self.actor_position(self.target)
        yaw = quat2euler(self.target.pose.q[0].cpu().numpy())[2]
        # any quarter turn closes on a pair of faces: take the one in [-pi/4, pi/4), near the rest wrist
        quat = top_down_quat(wrap_quarter_turn(yaw))
        up = np.array([0.0, 0.0, 1.0])
        return [
            keystep(cube + PRE_GRASP_HEIGHT * up, quat, gripper_open=True),
            keystep(cube, quat, gripper_open=False),
            keystep(cube + LIFT_HEIGHT * up, quat, gripper_open=False),
            keystep(self.actor_position(self.zone), quat, gripper_open=False),
        ]
