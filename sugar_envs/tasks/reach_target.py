"""Reach target.

**Task description:** move the gripper tip into the sphere of the named colour; two spheres of other colours
are distractors. Spheres are visual only (no collision).

**Instructions:** "reach the {c} target" / "touch the {c} ball with the panda gripper" / "reach the {c} sphere".

**Randomisations:** sphere centres uniform in the spawn box ``SPAWN_LOW``..``SPAWN_HIGH``, pairwise at least
``MIN_SEPARATION`` apart; target colour = ``COLOURS[variation]``, distractors two other distinct colours;
static workspace (no task rotation).

**Success conditions:** the tool-centre point is within ``TARGET_RADIUS`` of the target centre.

**Keysteps (expert):** 1. reach the target centre, gripper pointing down, open.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors

from sugar_envs.actions import keystep
from sugar_envs.base_task import SugarTaskEnv, set_actor_colour
from sugar_envs.colors import COLOURS
from sugar_envs.geometry import DOWN_QUAT
from sugar_envs.registry import Variations, register_task
from sugar_envs.sampling import other_colour_indices, sample_separated

TARGET_RADIUS = 0.025
"""Sphere radius (m); success when the tool is inside the target sphere."""
SPAWN_LOW = (-0.2, -0.25, 0.1)
SPAWN_HIGH = (0.15, 0.25, 0.35)
MIN_SEPARATION = 0.2


@register_task(
    "SugarReachTarget-v0",
    keystep_limit=1,
    variations=Variations.colours(COLOURS),
    instructions=("reach the {c} target", "touch the {c} ball with the panda gripper", "reach the {c} sphere"),
)
class ReachTarget(SugarTaskEnv):
    def build_objects(self) -> None:
        self.spheres = [
            actors.build_sphere(self.scene, TARGET_RADIUS, color=[1, 1, 1, 1], name=f"sphere_{i}",
                                body_type="kinematic", add_collision=False,
                                initial_pose=sapien.Pose(p=[0, 0, 0.3 + 0.1 * i]))
            for i in range(3)
        ]

    def place_objects(self) -> None:
        centres = sample_separated(self.rng, 3, SPAWN_LOW, SPAWN_HIGH, MIN_SEPARATION)
        colours = [self.variation, *other_colour_indices(self.rng, self.variation, 2)]
        for sphere, centre, colour in zip(self.spheres, centres, colours, strict=True):
            sphere.set_pose(sapien.Pose(p=centre))
            set_actor_colour(sphere, COLOURS[colour].rgb)

    @property
    def target(self):
        return self.spheres[0]

    def evaluate(self) -> dict:
        distance = torch.linalg.norm(self.agent.tcp.pose.p - self.target.pose.p, dim=1)
        return {"success": distance < TARGET_RADIUS, "distance": distance}

    def expert_keysteps(self) -> list[np.ndarray]:
        return [keystep(self.actor_position(self.target), DOWN_QUAT, gripper_open=True)]
